"""Tiny stages for the engine's tests, installed as a `dtpipe.stages` entry-point plugin by conftest.

They follow the stage contract like any plugin would. `slow` can pause mid-stage (to be killed):
when $DTPIPE_TEST_SIGNAL names a file, it creates that file and then waits for $DTPIPE_TEST_PAUSE s.
"""

from __future__ import annotations

import json
import logging
import os
import time

import numpy as np
from pydantic import Field

from dtpipe.artifacts import Collection, Mesh, PointCloud, ScanFiles
from dtpipe.stage import In, StageConfig, asset_path

log = logging.getLogger("dtpipe.stages.toy")


class source:
    """Read text files of 'x y z' rows, one cloud per file."""

    VERSION = 1
    TAKES = (In(ScanFiles, "files"),)
    GIVES = Collection[PointCloud]

    class Config(StageConfig):
        scale: float = Field(1.0, gt=0, description="Multiply coordinates by this.")

    @staticmethod
    def run(inputs, config):
        (files,) = inputs
        clouds = [
            PointCloud(points=np.loadtxt(f.path, ndmin=2) * config.scale, name=f.name) for f in files.files
        ]
        return Collection.of(clouds, PointCloud)


class merge:
    """Concatenate a collection of clouds."""

    VERSION = 1
    TAKES = (In(Collection[PointCloud], "clouds"),)
    GIVES = PointCloud

    class Config(StageConfig):
        pass

    @staticmethod
    def run(inputs, config):
        (clouds,) = inputs
        return PointCloud(points=np.concatenate([c.points for c in clouds]), name="merged")


class shift:
    """Add an offset to every coordinate."""

    VERSION = 1
    TAKES = (In(PointCloud, "cloud"),)
    GIVES = PointCloud

    class Config(StageConfig):
        offset: float = Field(1.0, description="Added to x, y and z.")
        fail: bool = Field(False, description="Raise instead (to test failures).")

    @staticmethod
    def run(inputs, config):
        (cloud,) = inputs
        if config.fail:
            raise RuntimeError("shift was asked to fail")
        # $DTPIPE_TEST_DRIFT stands in for a change of code without a VERSION bump.
        return cloud.replace(
            points=cloud.points + config.offset + float(os.environ.get("DTPIPE_TEST_DRIFT", 0))
        )


class sample:
    """Seeded random subset."""

    VERSION = 1
    TAKES = (In(PointCloud, "cloud"),)
    GIVES = PointCloud

    class Config(StageConfig):
        ratio: float = Field(0.5, gt=0, le=1, description="Fraction kept.")
        seed: int = Field(0, ge=0, description="Seed.")
        warn: bool = Field(False, description="Log a warning.")

    @staticmethod
    def run(inputs, config):
        (cloud,) = inputs
        if config.warn:
            log.warning("sample was asked to warn")
        rng = np.random.default_rng(config.seed)
        return cloud.select(np.sort(rng.choice(len(cloud), int(len(cloud) * config.ratio), replace=False)))


class slow:
    """Pass a cloud through after a pause (killed mid-stage by the tests)."""

    VERSION = 1
    TAKES = (In(PointCloud, "cloud"),)
    GIVES = PointCloud

    class Config(StageConfig):
        label: str = Field("a", description="Changes the key.")

    @staticmethod
    def run(inputs, config):
        (cloud,) = inputs
        signal = os.environ.get("DTPIPE_TEST_SIGNAL")
        if signal:
            open(signal, "w").close()
            time.sleep(float(os.environ.get("DTPIPE_TEST_PAUSE", "30")))
        return cloud.replace(points=cloud.points * 1.0)


class weigh:
    """Scale a cloud by the number in a 'weights' file (stands in for model weights), times the
    "gain" in the .json beside it, if there is one (stands in for a model's description)."""

    VERSION = 1
    TAKES = (In(PointCloud, "cloud"),)
    GIVES = PointCloud

    class Config(StageConfig):
        weights: asset_path(".json") | None = Field(None, description="A text file holding one number.")

    @staticmethod
    def run(inputs, config):
        (cloud,) = inputs
        factor = 1.0
        if config.weights:
            factor = float(config.weights.read_text())
            beside = config.weights.with_suffix(".json")
            if beside.is_file():
                factor *= json.loads(beside.read_text())["gain"]
        return cloud.replace(points=cloud.points * factor)


class lift:
    """Raise a cloud by `dz`, or onto a mesh's lowest vertex when one is given (its cloud port is
    the second: given a Collection, the stage runs once per item with the item on that port)."""

    VERSION = 1
    TAKES = (In(Mesh, "floor", optional=True), In(PointCloud, "cloud"))
    GIVES = PointCloud

    class Config(StageConfig):
        dz: float = Field(1.0, description="Added to z when no floor is given.")

    @staticmethod
    def run(inputs, config):
        floor, cloud = inputs
        dz = config.dz if floor is None else float(floor.vertices[:, 2].min() - cloud.points[:, 2].min())
        return cloud.replace(points=cloud.points + [0.0, 0.0, dz])


class crash:
    """Die as a native library would (a segfault) on a cloud of exactly `crash_at` points."""

    VERSION = 1
    TAKES = (In(PointCloud, "cloud"),)
    GIVES = PointCloud

    class Config(StageConfig):
        crash_at: int = Field(-1, description="The point count that kills the process.")

    @staticmethod
    def run(inputs, config):
        (cloud,) = inputs
        if len(cloud) == config.crash_at:
            import ctypes

            ctypes.string_at(0)  # reads address 0: SIGSEGV
        return cloud


STAGES = ("source", "merge", "shift", "sample", "slow", "weigh", "lift", "crash")
