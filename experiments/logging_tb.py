"""A run's metrics log: the rows of metrics.jsonl (`common.append_metrics`) and, with the training drivers'
`--tensorboard`, the same numbers as TensorBoard scalars in event files beside it, flushed row by row so that a long
run can be watched live: `tensorboard --logdir runs` (the UI is the `tensorboard` extra: pip install
'rpl_jax[tensorboard]'; writing needs only tensorboardX, a dependency, and no TensorFlow).

Tags are the rows' keys; a list value (experiments.rpl_all's one number per goal) becomes one tag per entry,
"key/0", "key/1", ... (goal i of the run's --goals), and a dict value "key/name". The step of every scalar is the
row's step key ("iteration" for experiments.rpl and rpl_all, "step" for experiments.imitation); strings and other
non-numbers are left out. The event files always hold exactly what metrics.jsonl holds: opening the log (after the
driver has truncated metrics.jsonl to the checkpoint it resumes from) replaces the folder's event files by one that
starts with the rows kept, and starts with TensorBoard's restart marker (a SessionLog START at step 0), so that a
TensorBoard already watching drops the points of the old files; the rows kept carry the wall time of the reopening,
not of their first writing.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from experiments import common

EVENTS_GLOB = "events.out.tfevents.*"  # the names of TensorBoard event files (tensorboardX's and TensorFlow's)


def scalar_items(row: Mapping[str, Any], step_key: str, prefix: str = "") -> Iterator[tuple[str, float]]:
    """(tag, value) of every number of a metrics row but the step: numbers and booleans as they are, lists and
    tuples one per entry ("key/i"), dicts one per key ("key/name"); anything else is skipped."""
    for key, value in row.items():
        if not prefix and key == step_key:
            continue
        tag = f"{prefix}{key}"
        if isinstance(value, Mapping):
            yield from scalar_items(value, step_key, prefix=f"{tag}/")
        elif isinstance(value, list | tuple):
            yield from scalar_items({str(i): v for i, v in enumerate(value)}, step_key, prefix=f"{tag}/")
        elif isinstance(value, bool | int | float):
            yield tag, float(value)
        elif hasattr(value, "__float__") and getattr(value, "ndim", 0) == 0:  # numpy scalars
            try:
                yield tag, float(value)
            except (TypeError, ValueError):
                continue


class MetricsLog:
    """metrics.jsonl of one run, plus TensorBoard event files in its folder when `tensorboard` is set.

    Args:
      path: the metrics.jsonl file (created on the first row; its folder holds the event files).
      step_key: the rows' step ("iteration", "step").
      tensorboard: also write TensorBoard events. Off: exactly `common.append_metrics`, and no event file is
        touched.
    """

    def __init__(self, path: str | Path, step_key: str, tensorboard: bool = False):
        self.path = Path(path)
        self.step_key = step_key
        self.writer = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            self.path.parent.mkdir(parents=True, exist_ok=True)
            for old in self.path.parent.glob(EVENTS_GLOB):
                old.unlink(missing_ok=True)
            # purge_step=0: a START marker at step 0, ahead of every point of this file.
            self.writer = SummaryWriter(logdir=str(self.path.parent), purge_step=0, flush_secs=10)
            for row in common.read_metrics(self.path):
                self._add(row)
            self.writer.flush()

    def _add(self, row: Mapping[str, Any]) -> None:
        step = row.get(self.step_key)
        if step is None or not isinstance(step, int | float) or not math.isfinite(step):
            return
        for tag, value in scalar_items(row, self.step_key):
            self.writer.add_scalar(tag, value, global_step=int(step))

    def append(self, row: Mapping[str, Any]) -> None:
        """Append `row` to metrics.jsonl (flushed and fsynced) and, with TensorBoard on, its scalars (flushed)."""
        common.append_metrics(self.path, row)
        self.add_scalars(row)

    def add_scalars(self, row: Mapping[str, Any]) -> None:
        """Only the TensorBoard half of `append`: for numbers merged into a row already in metrics.jsonl (the
        final evaluation of experiments.rpl, added to the last iteration's row)."""
        if self.writer is not None:
            self._add(row)
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def __enter__(self) -> MetricsLog:  # noqa: PYI034 (no subclasses)
        return self

    def __exit__(self, *exc) -> None:
        self.close()
