"""The run's report: the metrics table (text and Markdown) with the flow pictures."""

from __future__ import annotations

import re

from ..tasks.training import guards

COLUMNS = ("epe_all", "epe_noc", "epe_occ", "fl_all", "occ_f1")


def figure_name(spec: str) -> str:
    """File name (in RUN/vis) of a dataset's flow-picture figure."""
    return re.sub(r"[^A-Za-z0-9]+", "-", spec).strip("-")[:60] + ".png"


def _cell(value, std=None) -> str:
    """3 decimals, '-' for None, 'mean ± std' where a std is given."""
    if value is None:
        return "-"
    return f"{float(value):.3f}" + ("" if std is None else f" ± {float(std):.3f}")


def _model_name(row: dict) -> str:
    return f"{row['model']} ({row['members']} members)" if "members" in row else row["model"]


def _mean_cell(result: dict, column: str) -> str:
    """A mean, followed by (n/N) when it covers only n of the N sequences (the others had no value there)."""
    text = _cell(result["mean"].get(column), result.get("std", {}).get(column))
    total, over = len(result.get("sequences", [])), (result.get("mean_over") or {}).get(column)
    return text if over is None or over in (0, total) else f"{text} ({over}/{total})"


def _rows(report: dict) -> list[list[str]]:
    rows = [[r["dataset"], _model_name(r), *(_mean_cell(r, c) for c in COLUMNS)] for r in report["results"]]
    return rows + _members_rows(report)


def _members_rows(report: dict) -> list[list[str]]:
    """The "members" row: the mean pairwise EPE between a teacher's ensemble members (± its std over the
    teachers) in the epe_all column, on the pairs it was measured on (report["members"]; none without it)."""
    members = report.get("members")
    if not members or members.get("pairwise_epe") is None:
        return []
    per = {len(t["steps"]) for t in members["teachers"].values()}
    name = f"members ({'/'.join(map(str, sorted(per)))} per teacher: pairwise, {members['pairs']} pairs)"
    return [[members["dataset"], name, _cell(members["pairwise_epe"], members.get("pairwise_epe_std")),
             *("-" for _ in COLUMNS[1:])]]


def members_lines(members: dict) -> list[str]:
    """One line per teacher: its members' steps, the lr each one's last step trained with, their pairwise EPE."""
    out = []
    for name, t in members["teachers"].items():
        steps = ", ".join(f"{s} ({lr:.3g})" for s, lr in zip(t["steps"], t["lr"]))
        spread = "-" if t["pairwise_epe"] is None else f"{t['pairwise_epe']:.3f} px"
        out.append(f"{name}: steps (lr) {steps}; mean pairwise EPE {spread}")
    return out


def results_table(report: dict) -> str:
    """Aligned text table of the mean metrics of every (dataset, model), then what this invocation recomputed."""
    header = ["dataset", "model", *COLUMNS]
    rows = _rows(report)
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    line = lambda cells: "  ".join(c.ljust(w) if i < 2 else c.rjust(w)  # noqa: E731
                                   for i, (c, w) in enumerate(zip(cells, widths)))
    rule = "-" * len(line(header))
    redone = ", ".join(report.get("recomputed", [])) or "nothing (all stages reused)"
    return "\n".join([line(header), rule, *map(line, rows), rule,
                      f"wall {report['wall_s']:.1f} s; recomputed: {redone}"])


def render_markdown(report: dict) -> str:
    """report.md: the table, the stage summary and the pictures in RUN/vis."""
    header = ["dataset", "model", *COLUMNS]
    out = [f"# DistillFlow run report (preset `{report['preset']}`)", "",
           f"Wall time {report['wall_s']:.1f} s. Recomputed in this invocation: "
           f"{', '.join(report.get('recomputed', [])) or 'nothing'}.", "",
           "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in _rows(report)]
    if report.get("members"):
        m = report["members"]
        out += ["", "## Ensemble members", "",
                f"The teachers' members (teacher.members = {m['selection']}) and how much they differ: the mean "
                f"pairwise EPE between a teacher's members on the first {m['pairs']} pairs of {m['dataset']} "
                f"(0 = one model).", "", *(f"- {line}" for line in members_lines(m))]
    if report.get("defaults"):
        out += ["", "## What the defaults chose", "", *(f"- {line}" for line in report["defaults"])]
    degenerate = [w for w in report.get("warnings", []) if guards.is_degenerate(w)]
    notices = [w for w in report.get("warnings", []) if not guards.is_degenerate(w)]
    if degenerate:
        out += ["", "## Warnings: degenerate training", "",
                "A stage ran without learning (tasks/training/guards.py; thresholds in the config's `guards` section):", ""]
        out += [_warning_line(w) for w in degenerate]
    if notices:
        out += ["", "## Notices", "", "A stage learnt, but part of the method did not run as the paper has it "
                "(tasks/training/guards.py):", ""]
        out += [_warning_line(w) for w in notices]
    out += ["", "## Stages", ""]
    for name, info in report["stages"].items():
        out += stage_table(name, info)
    if report.get("curves"):
        out += ["", "## Training curves", "",
                "Loss (thin: each logged step, thick: its moving average), every logged loss term, learning "
                "rate, throughput (samples/s) and, when validated during training, validation EPE by step, for "
                "every teacher and the student (from each stage's metrics.jsonl).", "", f"![training curves]({report['curves']})"]
    out += ["", "## Flow pictures", "",
            "The first samples of each benchmark, one row each: frame 1, ground truth, each model's flow with its "
            "EPE, and the ensemble's confidence (white = confident). Every flow of a figure is drawn on one scale "
            "(Middlebury colour wheel); the key below it says how many pixels are full colour.", ""]
    for spec in dict.fromkeys(r["dataset"] for r in report["results"]):
        out.append(f"![{spec}](vis/{figure_name(spec)})")
    return "\n".join(out) + "\n"


def _warning_line(w: dict) -> str:
    """One finding of report.json's ``warnings`` as a Markdown list item."""
    return f"- **{w['stage']}** ({w['guard']}, {w['value']:.4g}): {w['message']}"


def _stage_cell(value) -> str:
    """A stage table cell: 4 significant digits for floats, lists joined, pipes escaped."""
    if isinstance(value, float):
        text = f"{value:.4g}"
    elif isinstance(value, (list, tuple)):
        text = ", ".join(str(v) for v in value)
    else:
        text = str(value)
    return text.replace("|", "\\|").replace("\n", " ")


def stage_table(name: str, info: dict) -> list[str]:
    """The Markdown lines of one stage: a heading and a table with a row per member (each dict-valued entry, e.g.
    the teachers t0, t1, ...) and one for the stage's own values, a column per key (nested keys dotted)."""
    rows = {}
    own = _flat({k: v for k, v in info.items() if not isinstance(v, dict)})
    members = {k: _flat(v) for k, v in info.items() if isinstance(v, dict)}
    if own or not members:
        rows[name] = own
    rows.update(members)
    columns = list(dict.fromkeys(k for row in rows.values() for k in row))
    if not columns:
        return [f"### {name}", "", "(nothing recorded)", ""]
    lines = [f"### {name}", "", "| | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
    lines += ["| " + " | ".join([f"**{r}**", *(_stage_cell(row[c]) if c in row else "" for c in columns)]) + " |"
              for r, row in rows.items()]
    return lines + [""]


def _flat(info: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in info.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        # None = not applicable (e.g. resumed_from of a fresh stage); warnings have their own section
        elif k not in ("fingerprint", "warnings") and v is not None:
            out[f"{prefix}{k}"] = v
    return out
