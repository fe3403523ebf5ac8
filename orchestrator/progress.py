"""Progress on the driver: one bar per teacher / stage (step, loss, ETA), fed by the actors' progress reports."""

from __future__ import annotations

import sys
import time

from tqdm import tqdm


def _finite(x) -> bool:
    return x is not None and x == x and abs(x) != float("inf")


class ProgressBoard:
    """tqdm bars by name when enabled, else one log line per report (at most every few seconds per name)."""

    def __init__(self, *, enabled: bool = True, log_every_s: float = 5.0):
        self.enabled = enabled
        self.bars: dict[str, tqdm] = {}
        self.totals: dict[str, int] = {}
        self._last_log: dict[str, float] = {}
        self._reported: set[str] = set()
        self._logged: dict[str, int] = {}
        self.log_every_s = log_every_s

    @staticmethod
    def interactive() -> bool:
        """True when stderr is a terminal: bars redraw with \\r and cursor moves, which only a terminal shows; a
        redirected stderr gets plain log lines instead."""
        return sys.stderr.isatty()

    def add(self, name: str, *, total: int, desc: str, initial: int = 0) -> None:
        """Open a bar (or a log stream) for ``name``."""
        self.totals[name] = total
        if self.enabled:
            self.bars[name] = tqdm(total=total, desc=desc, initial=initial, position=len(self.bars),
                                   leave=True, dynamic_ncols=True, file=sys.stderr)
        else:
            print(f"[{name}] start: {initial}/{total}", file=sys.stderr, flush=True)

    def update(self, name: str, progress: dict) -> None:
        """Show a progress report {step, steps, loss, eta_s}."""
        step, loss, eta = progress["step"], progress.get("loss"), progress.get("eta_s")
        if name in self.bars:
            bar = self.bars[name]
            if name not in self._reported:
                # the first report: the clock starts now, not when the bar opened (an actor may have waited in
                # Ray's queue for free CPUs), so the rate and ETA are the actor's own
                self._reported.add(name)
                bar.reset(total=self.totals[name])
                bar.initial = step  # the rate counts from here (a resumed stage starts mid-way)
            bar.n = step
            bar.set_postfix_str(f"loss {loss:.4f}" if _finite(loss) else "", refresh=False)
            bar.refresh()
            return
        now = time.monotonic()
        if self._logged.get(name) == step:
            return  # each step is logged once, however often the same report is polled
        if now - self._last_log.get(name, 0.0) >= self.log_every_s or step >= self.totals.get(name, step):
            self._last_log[name], self._logged[name] = now, step
            eta_text = f", ETA {eta:.0f} s" if _finite(eta) else ""
            loss_text = f", loss {loss:.4f}" if _finite(loss) else ""
            print(f"[{name}] step {step}/{self.totals.get(name, '?')}{loss_text}{eta_text}",
                  file=sys.stderr, flush=True)

    def advance(self, name: str, n: int = 1) -> None:
        """Count ``n`` more units done (labelling shards)."""
        if name in self.bars:
            self.bars[name].update(n)
        else:
            print(f"[{name}] +{n}", file=sys.stderr, flush=True)

    def finish(self, name: str) -> None:
        """Complete and close a bar."""
        bar = self.bars.pop(name, None)
        if bar is not None:
            bar.n = self.totals.get(name, bar.n)
            bar.refresh()
            bar.close()
        else:
            print(f"[{name}] done", file=sys.stderr, flush=True)

    def warn(self, message: str) -> None:
        """A warning that does not break the bars."""
        (tqdm.write if self.bars else print)(f"warning: {message}", file=sys.stderr)

    def close(self) -> None:
        for name in list(self.bars):
            self.bars.pop(name).close()
