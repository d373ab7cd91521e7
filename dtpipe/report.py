"""A run as one HTML page: `dtpipe report OUTPUT` writes OUTPUT/report.html (and `dtpipe run` does at
its end). The page is self-contained and opens offline from disk: pictures are PNGs made with
matplotlib and embedded, the twin's GLB is embedded and shown by three.js (dtpipe/viewer/viewer.js,
bundled with three by the set-up into viewer.min.js and inlined); without the bundle, or without
WebGL, the page shows a static picture of the twin instead.

What it reads: OUTPUT/summary.json (the run, its stages, their cache keys), the cache entries those
keys name (registered cloud, cleaning, segments, completion), OUTPUT/twin.glb and OUTPUT/eval.json
when they exist. A section whose entry the cache no longer holds says so and is left out.

    build(output, cache=None) -> (html bytes, notes)     pure: reads, never writes
"""

from __future__ import annotations

import base64
import html
import io
import json
import struct
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dtpipe.errors import BadInput

VIEWER = Path(__file__).parent / "viewer" / "viewer.min.js"
PIXELS = 560  # a plan's width: points are drawn into an image this wide, about as wide as it shows
DRAWN = 300_000  # at most this many points of a cloud drawn in a plan (evenly thinned): ~2 per pixel
STATION_COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf"]


def _esc(x: Any) -> str:
    return html.escape("" if x is None else str(x))


def _table(head: Sequence[str], rows: Iterable[Sequence[Any]], cls: str = "") -> str:
    body = "".join("<tr>" + "".join(f"<td>{_esc(c)}</td>" for c in r) + "</tr>" for r in rows)
    return (
        f'<table class="{cls}"><tr>' + "".join(f"<th>{_esc(h)}</th>" for h in head) + f"</tr>{body}</table>"
    )


def _png(fig, tight: bool = True) -> str:
    """The figure as a PNG data URI, cropped to what it draws where `tight` (one more layout pass)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight" if tight else None)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _img(src: str, alt: str, **attrs: str) -> str:
    extra = "".join(f' {k}="{_esc(v)}"' for k, v in attrs.items())
    return f'<img src="{src}" alt="{_esc(alt)}"{extra}>'


def _figure(width: float = 6.4, height: float = 4.4):
    """A figure with one metric plan axis. matplotlib's Figure without pyplot: no global state,
    no GUI backend, nothing to close (savefig renders with Agg)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height))
    ax = fig.subplots()
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    return fig, ax


def _extent(xy: np.ndarray, margin: float = 0.5) -> tuple[float, float, float, float]:
    """Where almost all of the points lie, plus a margin (stray far returns would shrink a site to a dot)."""
    if not len(xy):
        return (-1.0, 1.0, -1.0, 1.0)
    lo, hi = np.percentile(xy, [0.5, 99.5], axis=0)
    return (lo[0] - margin, hi[0] + margin, lo[1] - margin, hi[1] + margin)


class _Raster:
    """Points drawn straight into an image (numpy, linear in the points: a million take a fraction
    of a second), shown on a matplotlib axis with its metric extent; later layers draw over earlier."""

    def __init__(self, extent: tuple[float, float, float, float], width: int = PIXELS) -> None:
        x0, x1, y0, y1 = extent
        self.extent = extent
        self.scale = width / max(x1 - x0, 1e-9)
        self.image = np.ones((max(1, round((y1 - y0) * self.scale)), width, 3))

    def draw(self, xy: np.ndarray, colour, dot: int = 1) -> None:
        """xy : (n, 2) metres; colour : one RGB or (n, 3) RGB in [0, 1]; dot : square size, pixels."""
        h, w, _ = self.image.shape
        col = np.floor((xy[:, 0] - self.extent[0]) * self.scale).astype(np.int64)
        row = np.floor((xy[:, 1] - self.extent[2]) * self.scale).astype(np.int64)
        rgb = np.broadcast_to(np.asarray(colour, float), (len(xy), 3))
        for dr in range(dot):
            for dc in range(dot):
                r, c = row + dr, col + dc
                ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
                self.image[r[ok], c[ok]] = rgb[ok]

    def fill(self, tri: np.ndarray, colour: np.ndarray, chunk: int = 4_000_000) -> None:
        """Triangles seen from above, the highest surface at each pixel shown (a z-buffer).

        tri : (t, 3, 3) world metres; colour : (t, 3) RGB in [0, 1]. A pixel is a triangle's where
        its centre lies inside it; every triangle also marks the pixel of its centroid, so that
        those seen edge-on (walls) or smaller than a pixel still show. Triangles go in groups of
        at most `chunk` candidate pixels, so that memory stays bounded whatever their size."""
        h, w, _ = self.image.shape
        px = (tri[:, :, 0] - self.extent[0]) * self.scale - 0.5  # pixel centres at integers
        py = (tri[:, :, 1] - self.extent[2]) * self.scale - 0.5
        c0 = np.clip(np.ceil(px.min(1)), 0, w).astype(np.int64)
        r0 = np.clip(np.ceil(py.min(1)), 0, h).astype(np.int64)
        nc = np.maximum(np.clip(np.floor(px.max(1)), -1, w - 1).astype(np.int64) - c0 + 1, 0)
        nr = np.maximum(np.clip(np.floor(py.max(1)), -1, h - 1).astype(np.int64) - r0 + 1, 0)
        depth = np.full(h * w, -np.inf)
        centre = np.floor(py.mean(1) + 0.5).astype(np.int64), np.floor(px.mean(1) + 0.5).astype(np.int64)
        on = (centre[1] >= 0) & (centre[1] < w) & (centre[0] >= 0) & (centre[0] < h)
        self._top(depth, centre[0][on] * w + centre[1][on], tri[on, :, 2].mean(1), colour[on])
        boxes = nc * nr
        group = np.cumsum(boxes) // chunk
        for g in np.unique(group):
            ids = np.flatnonzero(group == g)
            face = np.repeat(ids, boxes[ids])  # each triangle's pixel box, flattened
            k = np.arange(len(face)) - np.repeat(np.cumsum(boxes[ids]) - boxes[ids], boxes[ids])
            col, row = c0[face] + k % np.maximum(nc[face], 1), r0[face] + k // np.maximum(nc[face], 1)
            (ax, bx, cx), (ay, by, cy) = px[face].T, py[face].T
            area = (bx - ax) * (cy - ay) - (cx - ax) * (by - ay)  # barycentric l1, l2 of the pixel centre:
            l1 = ((col - ax) * (cy - ay) - (cx - ax) * (row - ay)) / np.where(area == 0, 1, area)
            l2 = ((bx - ax) * (row - ay) - (col - ax) * (by - ay)) / np.where(area == 0, 1, area)
            inside = (area != 0) & (l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1)
            z = (
                tri[face, 0, 2]
                + l1 * (tri[face, 1, 2] - tri[face, 0, 2])
                + l2 * (tri[face, 2, 2] - tri[face, 0, 2])
            )
            self._top(depth, (row * w + col)[inside], z[inside], colour[face[inside]])

    def _top(self, depth: np.ndarray, where: np.ndarray, height: np.ndarray, colour: np.ndarray) -> None:
        """Paint each pixel `where` names with the colour of its highest sample, where that is
        higher than what `depth` (the pixel's height so far, flat) holds."""
        order = np.lexsort((height, where))  # by pixel, then height: the last of each pixel is on top
        where, height, colour = where[order], height[order], colour[order]
        last = np.r_[where[1:] != where[:-1], True] if len(where) else np.zeros(0, bool)
        where, height, colour = where[last], height[last], colour[last]
        higher = height > depth[where]
        depth[where[higher]] = height[higher]
        self.image.reshape(-1, 3)[where[higher]] = colour[higher]

    def show(self, ax) -> None:
        ax.imshow(self.image, extent=self.extent, origin="lower", interpolation="nearest")


def _thinned(n: int) -> slice:
    """Every k-th of n points, k the smallest step that keeps DRAWN or fewer (plans need no more)."""
    return slice(None, None, max(1, -(-n // DRAWN)))


def _xy(cloud, index: slice | np.ndarray) -> np.ndarray:
    """(m, 2) float64: world x, y of the cloud's points[index]."""
    return np.asarray(cloud.points[index], np.float64) @ cloud.pose[:2, :3].T + cloud.pose[:2, 3]


def _hex(c: str) -> np.ndarray:
    return np.array([int(c[i : i + 2], 16) / 255 for i in (1, 3, 5)])


def _plan_registration(cloud) -> str:
    """Plan view of the registered cloud, coloured by station, with each scanner's position."""
    fig, ax = _figure()
    every = _thinned(len(cloud))
    xy = _xy(cloud, every)
    raster = _Raster(_extent(xy))
    who = np.asarray(
        cloud.sensor_index[every] if cloud.sensor_index is not None else np.zeros(len(xy)), np.int64
    )
    palette = np.array([_hex(c) for c in STATION_COLOURS])
    order = np.argsort(-who, kind="stable")  # the first station drawn last, on top
    raster.draw(xy[order], palette[who[order] % len(palette)])
    raster.show(ax)
    for k, (name, S) in enumerate(zip(cloud.sensor_names, cloud.sensors, strict=True)):
        T = cloud.pose @ S
        ax.plot(T[0, 3], T[1, 3], marker="^", ms=9, color=STATION_COLOURS[k % len(STATION_COLOURS)], mec="k")
        ax.annotate(name, (T[0, 3], T[1, 3]), xytext=(5, 5), textcoords="offset points", fontsize=8)
    ax.set_title("registered scans, by station (triangles: scanners)", fontsize=9)
    return _png(fig)


def _row_hashes(a: np.ndarray) -> np.ndarray:
    """(n,) uint64: each (x, y, z) float32 row's bits mixed into one number, for set membership
    (two different rows share a hash with odds of about n^2 / 2^64)."""
    bits = np.ascontiguousarray(a, np.float32).view(np.uint32).astype(np.uint64)
    h = bits[:, 0] * np.uint64(0x9E3779B97F4A7C15)
    h = (h ^ bits[:, 1]) * np.uint64(0xBF58476D1CE4E5B9)
    return (h ^ bits[:, 2]) * np.uint64(0x94D049BB133111EB)


def _plan_removed(before, after) -> str:
    """Plan view of what denoise removed (red) over what it kept (grey): the points of `before`
    that `after` does not hold (denoise keeps points as they are)."""
    held = np.sort(_row_hashes(after.points))
    mine = _row_hashes(before.points)
    gone = (
        held[np.minimum(np.searchsorted(held, mine), len(held) - 1)] != mine
        if len(held)
        else np.ones(len(mine), bool)
    )
    kept = _xy(after, _thinned(len(after)))
    fig, ax = _figure()
    raster = _Raster(_extent(kept))
    raster.draw(kept, (0.72, 0.72, 0.72))
    raster.draw(_xy(before, gone), (0.84, 0.15, 0.16), dot=3)
    raster.show(ax)
    ax.set_title(
        f"denoise: {len(before) - len(after):,} points removed (red; the far ones off the plan)", fontsize=9
    )
    return _png(fig)


def _plan_segments(collection) -> str:
    """Plan view of every segment in its colour, equipment outlined by its box and labelled."""
    from matplotlib.patches import Rectangle

    from dtpipe import meshes

    items = sorted(collection, key=lambda i: i.meta.get("kind") != "structure")  # equipment over the floor
    step = _thinned(sum(len(i) for i in items)).step
    xy = [_xy(i, slice(None, None, step if i.meta.get("kind") == "structure" else 1)) for i in items]
    fig, ax = _figure()
    raster = _Raster(_extent(np.vstack(xy) if items else np.zeros((0, 2))))
    for item, at in zip(items, xy, strict=True):
        rgb = np.asarray(meshes.color(item.name, item.meta))
        if item.meta.get("kind") == "structure":
            rgb = 0.45 * rgb + 0.55  # light, so that the equipment stands out
        raster.draw(at, rgb, dot=1 if item.meta.get("kind") == "structure" else 2)
    raster.show(ax)
    for item, at in zip(items, xy, strict=True):
        if item.meta.get("kind") != "object" or not len(at):
            continue
        lo, hi = at.min(0), at.max(0)
        ax.add_patch(Rectangle(lo[:2], *(hi - lo)[:2], fill=False, ec="k", lw=0.8))
        ax.annotate(item.name, ((lo[0] + hi[0]) / 2, hi[1]), xytext=(0, 2), textcoords="offset points",
                    fontsize=7, ha="center")  # fmt: skip
    ax.set_title("segments: equipment boxed, structure by role", fontsize=9)
    return _png(fig)


def _completed(items: Sequence[Any]) -> str:
    """Side views (x-z) of the completed objects, one panel each: observed points grey, added orange."""
    from matplotlib.figure import Figure

    cols = min(5, len(items))
    rows = -(-len(items) // cols)
    fig = Figure(figsize=(2.4 * cols, 2.2 * rows))
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax in axes.ravel()[len(items) :]:
        ax.axis("off")
    for ax, item in zip(axes.ravel(), items, strict=False):
        c = item.meta.get("completion") or {}
        pts = item.world_points()
        n = min(int(c.get("observed", len(pts))), len(pts))
        xz = pts[:, [0, 2]]
        raster = _Raster(_extent(xz, 0.1), width=240)
        raster.draw(xz[:n], (0.5, 0.5, 0.5))
        raster.draw(xz[n:], (1.0, 0.5, 0.05), dot=2)
        raster.show(ax)
        ax.set_aspect("equal")
        ax.set_title(f"{item.name}: {c.get('method', '-')}, +{c.get('added', 0):,}", fontsize=8)
        ax.tick_params(labelsize=6)
        ax.locator_params(nbins=4)
    fig.tight_layout()
    return _png(fig, tight=False)


def _static_twin(glb: dict[str, dict]) -> str:
    """The twin from above, each mesh in its colour, shaded by how steep it is (the viewer's fallback):
    its triangles rasterised with a z-buffer, the highest surface at each pixel shown."""
    every = np.vstack([m["world"] for m in glb.values()]) if glb else np.zeros((1, 3))
    raster = _Raster(_extent(every[:, :2], 0.2))
    if glb:
        tri = np.concatenate([m["world"][m["faces"]] for m in glb.values()])  # (t, 3, 3)
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        up = np.abs(normal[:, 2]) / np.maximum(np.linalg.norm(normal, axis=1), 1e-12)
        base = np.concatenate([np.tile(m["colour"], (len(m["faces"]), 1)) for m in glb.values()])
        raster.fill(tri, base * (0.55 + 0.45 * up)[:, None])
    fig, ax = _figure(7.2, 5.0)
    raster.show(ax)
    ax.set_title("the twin from above", fontsize=9)
    return _png(fig)


def _glb_meshes(data: bytes) -> dict[str, dict]:
    """The GLB's meshes in dtpipe's Z-up world: {name: {world (n, 3), faces (m, 3), colour, top}}."""
    from dtpipe.io.gltf import Z_UP_TO_Y_UP

    if data[:4] != b"glTF":
        raise ValueError(f"starts with {data[:4]!r}, not b'glTF'")
    length = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20 : 20 + length])
    binary = data[20 + length + 8 :]
    kinds = {5126: np.float32, 5125: np.uint32}

    def read(i: int, width: int) -> np.ndarray:
        a = doc["accessors"][i]
        view = doc["bufferViews"][a["bufferView"]]
        start = view.get("byteOffset", 0) + a.get("byteOffset", 0)
        return np.frombuffer(binary, kinds[a["componentType"]], a["count"] * width, start).reshape(-1, width)

    back = np.linalg.inv(Z_UP_TO_Y_UP)
    out = {}
    for node in doc.get("nodes", []):
        if "mesh" not in node:
            continue
        (prim,) = doc["meshes"][node["mesh"]]["primitives"]
        T = back @ np.array(node.get("matrix", np.eye(4).ravel()), float).reshape(4, 4).T
        v = read(prim["attributes"]["POSITION"], 3).astype(float) @ T[:3, :3].T + T[:3, 3]
        colour = doc["materials"][prim["material"]]["pbrMetallicRoughness"]["baseColorFactor"][:3]
        out[node["name"]] = {"world": v, "faces": read(prim["indices"], 1).reshape(-1, 3).astype(np.int64),
                             "colour": colour, "top": float(v[:, 2].max())}  # fmt: skip
    return out


class _Artefacts:
    """The cache entries the run's summary names, loaded once each by stage type; a missing one is
    None, and a note says which section it takes away."""

    def __init__(self, summary: dict[str, Any], cache) -> None:
        self.cache, self.notes = cache, []
        self.stages: dict[str, dict[str, Any]] = {}
        for s in summary.get("stages", []):
            self.stages.setdefault(s["type"], s)
        self._loaded: dict[str, Any] = {}

    def __call__(self, kind: str, section: str):
        if kind not in self.stages:
            return None
        if kind not in self._loaded:
            self._loaded[kind] = self._load(self.stages[kind])
            if self._loaded[kind] is None:
                self.notes.append(
                    f"{section}: the {kind} stage's cache entry is gone (cache gc?); rerun to see it"
                )
        return self._loaded[kind]

    def _load(self, stage: dict[str, Any]):
        from dtpipe.errors import CorruptEntry

        entry = self.cache.lookup(stage["type"], stage["key"]) if stage.get("key") else None
        if entry is None:
            return None
        try:
            return self.cache.load(entry)
        except (CorruptEntry, OSError, ValueError):
            return None


def _fmt_bytes(n: int | None) -> str:
    return "-" if not n else f"{n / 2**20:.0f} MiB"


def _counts(c: dict[str, Any] | None) -> str:
    return ", ".join(f"{v:,} {k}" if isinstance(v, int) else f"{v} {k}" for k, v in (c or {}).items())


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.1f} %"


def _section(name: str, title: str, *body: str) -> str:
    return f'<section id="{name}"><h2>{title}</h2>' + "".join(body) + "</section>"


def _run_section(summary: dict[str, Any]) -> str:
    """Status, warnings and errors first, then every stage and every input."""
    status = _esc(summary.get("status"))
    head = [f"<h1>{_esc(summary.get('pipeline'))}</h1>",
            f'<p class="status {status}">status <b>{status}</b> · run {_esc(summary.get("run_id"))} · '
            f"{summary.get('seconds', 0):.1f} s · config {_esc(summary.get('config_hash'))} · "
            f"dtpipe {_esc(summary.get('dtpipe'))}</p>"]  # fmt: skip
    if summary.get("error"):
        head.append(f'<p class="error">error: {_esc(summary["error"])}</p>')
    warnings = [(s["tag"], w) for s in summary.get("stages", []) for w in s.get("warnings", [])]
    if warnings:
        head.append('<ul class="warnings">' + "".join(f"<li><b>{_esc(t)}</b>: {_esc(w)}</li>" for t, w in warnings)
                    + "</ul>")  # fmt: skip
    stages = [(s["tag"], s["type"], s["status"], f"{s.get('seconds') or 0:.2f}", _fmt_bytes(s.get("peak_rss_bytes")),
               _counts(s.get("counts")), (s.get("key") or "")[:12], s.get("reason") or "")
              for s in summary.get("stages", [])]  # fmt: skip
    inputs = [
        (i["name"], f"{i.get('size', 0):,}", i.get("sha256", "")[:16]) for i in summary.get("inputs", [])
    ]
    return "".join(head) + _section(
        "run", "The run",
        _table(["stage", "type", "status", "seconds", "peak memory", "output", "key", "why it ran"], stages, "stages"),
        "<h3>Inputs</h3>", _table(["file", "bytes", "sha256"], inputs))  # fmt: skip


def _registration_section(cloud) -> str:
    """The registered cloud by station, and which pairs the registration used and how well they fit."""
    report = cloud.meta.get("registration") or {}
    pairs = [(p.get("a"), p.get("b"), f"{p.get('fitness', 0):.3f}", f"{100 * p.get('rmse', 0):.2f}", p.get("used"))
             for p in report.get("pairs", [])]  # fmt: skip
    refine = [(p.get("scan"), p.get("onto"), f"{p.get('fitness', 0):.3f}", f"{100 * p.get('rmse', 0):.2f}")
              for p in report.get("refinement", [])]  # fmt: skip
    body = [_img(_plan_registration(cloud), "registered scans by station", id="img-registration"),
            f"<p>method <b>{_esc(report.get('method'))}</b> (asked: {_esc(report.get('requested'))}); "
            f"{len(cloud.sensors)} station(s); dropped: {_esc(', '.join(report.get('dropped', [])) or 'none')}</p>"]  # fmt: skip
    if pairs:
        body.append(_table(["scan", "with", "fitness", "RMSE (cm)", "used"], pairs))
    if refine:
        body.append(_table(["scan", "onto", "fitness", "RMSE (cm)"], refine))
    return _section("registration", "Registration", *body)


def _cleaning_section(registered, before, after) -> str:
    """How many points downsample and denoise took away, and where denoise took them."""
    picture, removed = _plan_removed(before, after), len(before) - len(after)
    rows = []
    if registered is not None and registered is not before:
        rows.append(
            ("downsample", f"{len(registered):,}", f"{len(before):,}", f"{len(registered) - len(before):,}")
        )
    rows.append(("denoise", f"{len(before):,}", f"{len(after):,}", f"{removed:,}"))
    return _section("cleaning", "Cleaning", _table(["stage", "in", "out", "removed"], rows),
                    _img(picture, "what denoise removed", id="img-denoise"))  # fmt: skip


def _segmentation_section(segments) -> str:
    """Every segment from above, equipment boxed; the clusters segment dropped and why."""
    def cls(m) -> str:
        score = m.get("class_score")
        return m.get("class", "") + (f" ({score:.2f})" if isinstance(score, int | float) else "")

    items = [(i.name, i.meta.get("kind"), cls(i.meta), f"{len(i):,}") for i in segments]
    dropped = [(f"{d.get('points', 0):,}", f"{d.get('size_m', 0):.2f}", ", ".join(f"{c:.2f}" for c in d.get("centre", [])),
                d.get("reason", "")) for d in segments.meta.get("dropped", [])]  # fmt: skip
    return _section("segmentation", "Segmentation",
                    _img(_plan_segments(segments), "segments from above", id="img-segments"),
                    _table(["segment", "kind", "class (probability)", "points"], items), "<h3>Dropped</h3>",
                    _table(["points", "size (m)", "centre", "why"], dropped) if dropped else "<p>nothing</p>")  # fmt: skip


def _completion_section(done) -> str:
    """Per completed object: which completer won the self-check, what it added, observed vs added."""
    rows, shown, wins = [], [], {}
    for item in done:
        c = item.meta.get("completion")
        if not c:
            continue
        best = (c.get("scores") or {}).get(c.get("method"), {})
        rows.append((item.name, c.get("method"), f"{c.get('observed', 0):,}", f"{c.get('added', 0):,}",
                     f"{best['score']:.3f}" if "score" in best else "-"))  # fmt: skip
        shown.append(item)
        wins[c.get("method")] = wins.get(c.get("method"), 0) + 1
    chosen = ", ".join(f"{k} {v}" for k, v in sorted(wins.items(), key=lambda kv: str(kv[0])))
    picture = (
        [_img(_completed(shown), "observed (grey) and added (orange) points", id="img-completion")]
        if shown
        else []
    )
    return _section("completion", "Completion", f"<p>chosen: {_esc(chosen or 'nothing completed')}</p>",
                    _table(["object", "chosen", "observed", "added", "score"], rows), *picture)  # fmt: skip


def _twin_section(data: bytes, notes: list[str]) -> str:
    """The twin's GLB embedded and shown by the bundled three.js viewer, with a static picture that
    the page shows instead where the viewer cannot run (no bundle, no WebGL)."""
    try:
        glb = _glb_meshes(data)
    except (ValueError, KeyError, IndexError, TypeError, struct.error) as e:  # not a GLB dtpipe wrote
        notes.append(
            f"twin: twin.glb is not a GLB this dtpipe can read ({type(e).__name__}: {e}); rerun export"
        )
        return ""
    static = _img(_static_twin(glb), "the twin from above", id="twin-static-img")
    viewer = VIEWER.read_text() if VIEWER.is_file() else None
    if viewer is None:
        notes.append(
            "twin: the 3D viewer is not built (scripts/setup.sh builds it with npm); a static picture instead"
        )
    body = ['<div class="twin"><div id="twin-view"' + (" hidden" if viewer is None else "") + "></div>",
            '<div class="side"><ul id="twin-objects"></ul><table id="twin-selected"></table></div></div>',
            f'<p id="twin-note"></p><div id="twin-static"{"" if viewer is None else " hidden"}>{static}</div>',
            f'<script type="application/octet-stream" id="twin-glb">{base64.b64encode(data).decode()}</script>']  # fmt: skip
    if viewer is not None:
        body.append("<script>" + viewer.replace("</script", "<\\/script") + "</script>")
    names = "".join(f"<li>{_esc(n)}</li>" for n in glb)
    body.append(f'<details><summary>{len(glb)} objects</summary><ul class="names">{names}</ul></details>')
    return _section("twin", "The twin", *body)


def _scores_section(ev: dict[str, Any]) -> str:
    """eval.json's coverage (seen and hidden surface within 5 cm) and registration errors."""
    at = lambda d, k: (d.get(k) or {}).get("5cm") if isinstance(d, dict) else None  # noqa: E731
    cov = ev.get("coverage") or {}
    body = []
    eq = cov.get("equipment") or {}
    if eq:
        mean = eq.get("mean_over_objects") or {}
        body.append(_table(["equipment within 5 cm", "all", "seen", "hidden", "hidden, mean over objects"],
                           [["", _pct(at(eq, "all")), _pct(at(eq, "seen")), _pct(at(eq, "hidden")),
                             _pct(at(mean, "hidden"))]]))  # fmt: skip
    rows = [(r.get("surface"), r.get("class", ""), _pct(r.get("seen_share")), _pct(at(r, "seen")),
             _pct(at(r, "hidden")), _pct(at(r, "all"))) for r in cov.get("surfaces") or []]  # fmt: skip
    rows += [(role, "structure", _pct(r.get("seen_share")), _pct(at(r, "seen")), _pct(at(r, "hidden")),
              _pct(at(r, "all"))) for role, r in (cov.get("structure") or {}).items()]  # fmt: skip
    if rows:
        body.append(_table(["surface", "class", "seen share", "seen 5 cm", "hidden 5 cm", "all 5 cm"], rows))
    stations = (ev.get("registration") or {}).get("stations") or []
    if stations:
        body.append(_table(["station", "registered", "rotation error (deg)", "translation error (mm)"],
                           [(t.get("station"), t.get("registered"), f"{t.get('rotation_deg') or 0:.4f}",
                             f"{1000 * (t.get('translation_m') or 0):.2f}") for t in stations]))  # fmt: skip
    return _section("scores", "Scores", *body)


def _read_json(path: Path, what: str, fix: str) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BadInput(str(path), f"not JSON ({e})", fix=fix) from None
    if not isinstance(doc, dict):
        raise BadInput(str(path), f"expected {what} (a JSON object), found {type(doc).__name__}", fix=fix)
    return doc


def build(output: Path, cache=None) -> tuple[bytes, list[str]]:
    """report.html for the run in `output`: (the page, notes on what it left out and why)."""
    from dtpipe import __version__
    from dtpipe.cache import Cache

    summary_path = output / "summary.json"
    if not summary_path.is_file():
        raise BadInput(str(summary_path), "no summary.json: not the output folder of a dtpipe run",
                       fix="give the folder `dtpipe run` wrote (its `output:`)")  # fmt: skip
    summary = _read_json(summary_path, "a run summary", "rerun the pipeline to rewrite it")
    if cache is None:
        cache = Cache(summary.get("cache")) if summary.get("cache") else Cache()
    get = _Artefacts(summary, cache)
    sections = [_run_section(summary)]
    registered = get("register", "registration")
    if registered is not None:
        sections.append(_registration_section(registered))
    if "denoise" in get.stages:
        before = get("downsample", "cleaning") if "downsample" in get.stages else registered
        after = get("denoise", "cleaning")
        if before is not None and after is not None:
            sections.append(_cleaning_section(registered, before, after))
    segments = get("segment", "segmentation")
    if segments is not None:
        sections.append(_segmentation_section(segments))
    done = get("complete", "completion")
    if done is not None:
        sections.append(_completion_section(done))
    notes = get.notes
    if (output / "twin.glb").is_file():
        sections.append(_twin_section((output / "twin.glb").read_bytes(), notes))  # "" when unreadable
    else:
        notes.append("twin: no twin.glb in the output (add glb to export.formats)")
    if (output / "eval.json").is_file():
        ev = _read_json(output / "eval.json", "eval.json", "rerun `dtpipe eval run` to rewrite it")
        sections.append(_scores_section(ev))
    if notes:
        sections.append(
            _section("notes", "Left out", "<ul>" + "".join(f"<li>{_esc(n)}</li>" for n in notes) + "</ul>")
        )
    page = _PAGE.format(title=_esc(f"{summary.get('pipeline')} · dtpipe report"), version=_esc(__version__),
                        body="\n".join(sections))  # fmt: skip
    return page.encode(), notes


_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{title}</title>
<meta name="generator" content="dtpipe {version}">
<style>
body {{ font: 14px/1.4 system-ui, sans-serif; margin: 1.5em auto; max-width: 1200px; color: #222; }}
h1 {{ margin-bottom: 0.2em; }} h2 {{ border-bottom: 1px solid #ccc; margin-top: 1.6em; }}
table {{ border-collapse: collapse; margin: 0.6em 0; }} td, th {{ padding: 2px 8px; border-bottom: 1px solid #eee; text-align: left; }}
.status.ok b {{ color: #2a7a2a; }} .status.failed b, .error {{ color: #b22; }}
.warnings li {{ color: #8a5a00; }}
.cards {{ display: flex; flex-wrap: wrap; gap: 8px; }} figure {{ margin: 0; }} figcaption {{ font-size: 12px; }}
.twin {{ display: flex; gap: 12px; }} #twin-view {{ flex: 1; min-height: 560px; }}
.side {{ width: 300px; }} #twin-objects {{ list-style: none; padding: 0; margin: 0; max-height: 300px; overflow: auto; }}
#twin-objects li {{ cursor: pointer; padding: 2px 6px; }} #twin-objects li.on {{ background: #ffe9a8; }}
#twin-selected th {{ width: 90px; }}
</style></head><body>
{body}
</body></html>
"""


def batch_page(doc: dict[str, Any], output: Path) -> bytes:
    """batch.html for a batch.json document: one row per folder (status, attempts, seconds, stages
    run, error) linking its report.html, relative to `output` where the batch writes it."""
    import os

    counts = doc.get("counts", {})
    rows = []
    for f in doc.get("folders", []):
        link = ""
        if f.get("summary"):
            page = Path(f["summary"]).with_name("report.html")
            if page.is_file():
                rel = Path(os.path.relpath(page, output)).as_posix()
                link = f'<a href="{_esc(rel)}">report</a>'
        cells = [f.get("name"), f.get("status"), f.get("attempts"), f"{f.get('seconds') or 0:.1f}",
                 f.get("stages_run"), f.get("error") or ""]  # fmt: skip
        rows.append(f'<tr class="{_esc(f.get("status"))}">' + "".join(f"<td>{_esc(c)}</td>" for c in cells)
                    + f"<td>{link}</td></tr>")  # fmt: skip
    head = "".join(
        f"<th>{h}</th>" for h in ("folder", "status", "attempts", "seconds", "stages run", "error", "")
    )
    summary = " · ".join(f"{k} {v}" for k, v in counts.items() if v)
    body = (f"<h1>{_esc(Path(doc.get('pipeline', '')).name)} over {_esc(doc.get('root'))}</h1>"
            f"<p>{_esc(summary)} · {doc.get('seconds', 0):.1f} s · {_esc(doc.get('executor'))}</p>"
            f'<table class="batch"><tr>{head}</tr>{"".join(rows)}</table>')  # fmt: skip
    from dtpipe import __version__

    return _PAGE.format(title=_esc(f"batch · {Path(doc.get('pipeline', '')).name}"), version=_esc(__version__),
                        body=body).replace("</style>", ".batch tr.failed td { color: #b22; }\n</style>").encode()  # fmt: skip


def stale(output: Path) -> bool:
    """Whether OUTPUT/report.html is missing or older than what it shows (the run, twin, scores)."""
    page = output / "report.html"
    if not page.is_file():
        return True
    shown = [output / n for n in ("summary.json", "twin.glb", "eval.json")]
    return any(p.is_file() and p.stat().st_mtime_ns > page.stat().st_mtime_ns for p in shown)


def write(output: Path, cache=None) -> tuple[Path, list[str]]:
    """Build the report and write it atomically to OUTPUT/report.html: (its path, notes)."""
    from dtpipe.atomic import write_atomic

    page, notes = build(output, cache)
    path = output / "report.html"
    write_atomic(path, page)
    return path, notes
