"""The engine: for each stage, compute its key, reuse the cached entry or run the stage, persist, record.

    pipeline (config.Pipeline) --plan()--> Plan: one Step per stage, each with its cache key and the
    reason it will run (or None: cached) --execute()--> cache entries, OUTPUT/run.mcap, exported files,
    OUTPUT/summary.json and OUTPUT/config.resolved.yaml

    planning.py keys and the reason each stage runs
    runner.py   the Runner: stages in order, cache entries, record, the summary at the end
    invoke.py   calling one stage: memory budget, mapped inputs, log capture, output checks
    writer.py   the write-behind thread
    outputs.py  the output folder: summary, resolved config, the files stages owe it
    report.py   Observer, StageResult, RunResult, peak memory

The engine knows no stage by name; it only speaks the stage contract (dtpipe.stage) and artefact
types (dtpipe.artifacts). It never prints: it reports to an `Observer`, which the CLI draws.
"""

from dtpipe.engine.outputs import RECORD, RESOLVED, SUMMARY, cleanup_output, previous_summary
from dtpipe.engine.planning import Plan, Step, config_hash, plan
from dtpipe.engine.report import Observer, RunResult, StageResult
from dtpipe.engine.runner import execute, run

__all__ = [
    "RECORD",
    "RESOLVED",
    "SUMMARY",
    "Observer",
    "Plan",
    "RunResult",
    "StageResult",
    "Step",
    "cleanup_output",
    "config_hash",
    "execute",
    "plan",
    "previous_summary",
    "run",
]
