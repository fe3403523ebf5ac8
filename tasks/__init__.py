"""Single-process stages, data and metrics (no Ray).

Importing the package sets the environment that makes CPU results reproducible from one process to the next,
before torch loads MKL (it reads the variable once, at load): ``MKL_CBWR=AUTO,STRICT``, MKL's conditional numerical
reproducibility. Without it MKL's vector maths (``torch.exp`` on CPU, used by the smoothness loss) chooses its code
path once per process (within one process the same values gave the same exp at every buffer offset tried), so the
same tiny student on 2 threads ended with one of two or three results in its last bits (5 fresh processes of 34), and
a run resumed in a new process could not end bitwise equal to the uninterrupted one. A user's own value wins. Code
that imports torch before ``tasks`` (a notebook) should set the variable itself.
"""

import os as _os

#: environment variables every process of a run gets (the CLI, Ray workers through the runtime env, loader workers)
REPRODUCIBLE_ENV = {"MKL_CBWR": "AUTO,STRICT"}

for _key, _value in REPRODUCIBLE_ENV.items():
    _os.environ.setdefault(_key, _value)
