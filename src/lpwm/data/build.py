"""Writing a whole dataset from a plan of episodes, with a progress bar and a report.

Generators, the importer and the readers describe what to write as a plan: for each split, a list
of (name, source, make) where make() returns the Episode. `build_dataset` writes it (all or
nothing: a failure removes what it wrote), excluding, when asked, the episodes whose make() raises
DataError, and reports every exclusion with its reason.
"""
from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Optional

from lpwm.data.format import DataError, DatasetWriter, Episode, building
from lpwm.progress import progress_bar

Plan = dict  # {split: [(name: str, source: str, make: Callable[[], Optional[Episode]]), ...]}


@dataclass
class BuildReport:
    """What was written (episodes per split, frames, time) and what was left out, with reasons."""

    out_dir: str
    splits: dict = field(default_factory=dict)
    frames: int = 0
    seconds: float = 0.0
    excluded: list = field(default_factory=list)  # (source, reason)
    notes: list = field(default_factory=list)  # other things the user should know (ignored files, ...)

    @property
    def frames_per_s(self) -> float:
        return self.frames / max(self.seconds, 1e-9)

    def format(self) -> str:
        lines = [f"wrote {self.out_dir}: " + ", ".join(f"{k} {v}" for k, v in self.splits.items())
                 + f" episodes, {self.frames} frames in {self.seconds:.1f} s ({self.frames_per_s:.0f} frames/s)"]
        if self.excluded:
            lines.append(f"excluded {len(self.excluded)} episodes:")
            lines += [f"  {why}" if why.startswith(src) else f"  {src}: {why}" for src, why in self.excluded]
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


def build_dataset(out_dir, plan: Plan, overwrite: bool = False, meta: Optional[dict] = None,
                  skip_bad: bool = False, desc: str = "write", progress: bool = True,
                  report: Optional[BuildReport] = None) -> BuildReport:
    """Write every planned episode; make() may also return None to exclude an episode (it must
    then have added the reason to the report). Splits left with no episodes are not written."""
    rep = report or BuildReport(str(out_dir))
    total = sum(len(v) for v in plan.values())
    t0 = time.perf_counter()
    with building(out_dir, overwrite), \
            progress_bar(total=total, desc=desc, unit="ep", disable=not progress) as bar:
        for split, items in plan.items():
            episodes = _made(items, rep, skip_bad, bar)
            first = next(episodes, None)
            if first is None:
                rep.notes.append(f"split {split!r}: no episodes left, not written")
                continue
            with DatasetWriter(out_dir, split, overwrite=overwrite, meta=meta) as w:
                for name, ep in itertools.chain([first], episodes):
                    w.add(ep, name=name)
                    rep.frames += ep.length
                rep.splits[split] = len(w)
    rep.seconds = time.perf_counter() - t0
    return rep


def _made(items, rep: BuildReport, skip_bad: bool, bar):
    for name, source, make in items:
        try:
            ep = make()
        except DataError as e:
            if not skip_bad:
                raise
            rep.excluded.append((str(source), str(e)))
            ep = None
        bar.update(1)
        if ep is not None:
            yield name, ep


def plan_from_function(counts: dict, make: Callable[[int], Episode], prefix: str = "") -> Plan:
    """A plan of sum(counts) episodes made by make(i), the first counts['train'] in train, then
    the next splits in order; episode i is named f"{split}_{i:06d}"."""
    plan, i = {}, 0
    for split, n in counts.items():
        plan[split] = [(f"{prefix}{split}_{j:06d}", f"episode {j}", (lambda j=j: make(j))) for j in range(i, i + n)]
        i += n
    return plan
