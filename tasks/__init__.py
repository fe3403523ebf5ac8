"""Single-process stages, data and metrics (no Ray).

Importing the package sets the environment that makes CPU results reproducible from one process to the next:
``MKL_CBWR=AUTO,STRICT``, MKL's conditional numerical reproducibility (fixed code path, cache sizes and reductions;
strict for its gemm). MKL reads the variable once, at its first call: set after ``import torch`` but before the first
matmul it takes effect, after it not. In a student's step MKL computes the cost volume's batched matmuls
(models/correlation.py): ``MKL_CBWR=COMPATIBLE`` changes them and the student's weights, while ``torch.exp``,
``torch.log`` and the convolutions (oneDNN) give the same bits under every value tried. On an Intel Xeon (commit
799164f), without the variable, the same tiny student on 2 threads ended with one of two or three results in its last
bits (5 fresh processes of 34; 0 of 32 with it); on an AMD EPYC it gives the same bits in every process even without
it (24 of 24). A user's own value wins. Code that calls MKL before importing ``tasks`` (a notebook's first matmul)
should set it itself.
"""

import os as _os

#: environment variables every process of a run gets (the CLI, Ray workers through the runtime env, loader workers)
REPRODUCIBLE_ENV = {"MKL_CBWR": "AUTO,STRICT"}

for _key, _value in REPRODUCIBLE_ENV.items():
    _os.environ.setdefault(_key, _value)
