"""What a run reports: the Observer the CLI draws, each stage's StageResult, the RunResult, and the
process's peak memory, which each result carries."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dtpipe.artifacts import Artifact
from dtpipe.engine.planning import Plan, Step


class Observer:
    """What the engine reports while it runs. The CLI draws these; tests may collect them."""

    def planned(self, plan: Plan) -> None: ...
    def started(self, step: Step) -> None: ...
    def progressed(self, step: Step, fraction: float, note: str) -> None: ...
    def logged(self, step: Step | None, level: int, message: str) -> None: ...
    def finished(self, step: Step, result: StageResult) -> None: ...


@dataclass
class StageResult:
    tag: str
    type: str
    status: str  # run | cached | failed | skipped
    key: str
    reason: str | None = None
    seconds: float = 0.0  # the stage's own compute in this run (0 when cached)
    persist: float = 0.0  # writing the cache entry (writer thread)
    record: float = 0.0  # encoding and writing its record, writing output files (writer thread)
    engine: float = 0.0  # what the engine itself added on the main thread, outside the stage
    computed: float = 0.0  # for a cached stage: how long it took when it ran
    peak_rss: int | None = None  # peak resident memory of the process while the stage ran, bytes
    counts: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @classmethod
    def ran(cls, step: Step, seconds: float, counts: dict[str, int], warnings: list[str]) -> StageResult:
        """`step` computed for `seconds`; its peak memory is read now."""
        return cls._timed(step, "run", seconds, warnings, counts)

    @classmethod
    def failed(cls, step: Step, seconds: float, warnings: list[str]) -> StageResult:
        """`step` raised after `seconds`; the peak memory it reached is read now (an out-of-budget hint)."""
        return cls._timed(step, "failed", seconds, warnings, {})

    @classmethod
    def _timed(
        cls, step: Step, status: str, seconds: float, warnings: list[str], counts: dict[str, int]
    ) -> StageResult:
        return cls(
            step.tag,
            step.node.stage.type,
            status,
            step.key,
            step.reason,
            seconds,
            counts=counts,
            warnings=warnings,
            peak_rss=peak_rss(),
        )

    @classmethod
    def cached(cls, step: Step, status: Mapping[str, Any], output: Callable[[], Artifact]) -> StageResult:
        """`step` taken from its cache entry, whose marker is `status`: the counts and seconds it
        keeps (the counts of `output()`, loaded only when the marker has none)."""
        counts = status.get("counts") or output().counts()
        return cls(
            step.tag,
            step.node.stage.type,
            "cached",
            step.key,
            None,
            counts=counts,
            computed=float(status.get("seconds", 0.0)),
        )

    @classmethod
    def skipped(cls, step: Step) -> StageResult:
        """`step` left out by --until."""
        return cls(step.tag, step.node.stage.type, "skipped", step.key, "after --until")

    def as_json(self) -> dict[str, Any]:
        return {
            "tag": self.tag,
            "type": self.type,
            "status": self.status,
            "reason": self.reason,
            "seconds": round(self.seconds, 4),
            "persist_seconds": round(self.persist, 4),
            "record_seconds": round(self.record, 4),
            "engine_seconds": round(self.engine, 4),
            "compute_seconds": round(self.computed if self.status == "cached" else self.seconds, 4),
            "peak_rss_bytes": self.peak_rss,
            "key": self.key,
            "counts": self.counts,
            "warnings": self.warnings,
        }


@dataclass
class RunResult:
    summary: dict[str, Any]
    output: Path
    results: list[StageResult]

    @property
    def ran(self) -> list[str]:
        return [r.tag for r in self.results if r.status == "run"]

    @property
    def cached(self) -> list[str]:
        return [r.tag for r in self.results if r.status == "cached"]


def reset_peak_rss() -> None:
    """Start a new peak-memory window (Linux: VmHWM restarts from the current RSS)."""
    with contextlib.suppress(OSError):
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")


def peak_rss(field: str = "VmHWM") -> int | None:
    """Peak resident memory (bytes) since the last reset (`field` VmRSS: the current), or None
    where /proc does not tell."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(f"{field}:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None
