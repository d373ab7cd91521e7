"""What kind of equipment a segmented object is: shape features of its points and a small network.

    model = Classifier.load(SHIPPED)              # or a file `dtpipe train-classifier` wrote
    label, score, probs = model.predict(points)   # points (n, 3), metres, Z up, any yaw and place

**Features** (`features`, `N_FEATURES` numbers). The object's points are put in the frame of their
upright box (`upright`: centre on the footprint's minimum-area rectangle, x along its long side,
z from the lowest point), at most `SAMPLE` of them drawn with a fixed seed, so the numbers depend
on the shape, not on where it stands, how it is turned or how densely it was scanned. Every feature
is a fraction or a ratio except the three sizes (as logarithms of metres), and every one is folded
to be the same for the box turned by 180 degrees (|x|, |y|):

- sizes and proportions: log length, width, height; width / length, height / length;
- where the points are: histograms of height (8 bands), of |x| and |y| across the box (4 each) and
  of the plan radius from the centre (5), so a shell, a slab and a frame differ;
- a circle through the middle band in plan: its residual and radius against the box, and the share of
  16 sectors round it that hold points (a vessel's shell);
- local surface (PCA of each point's 12 neighbours): the histogram of |normal z| (4), mean surface
  variation, the share of thin linear parts (posts, arms, pipes) and of flat patches;
- levels: the height histogram of the points on horizontal patches (8 bands: a table's top,
  shelves);
- per height quarter: the share of a 3 x 3 grid over the folded plan (|x|, |y|) it fills, and its
  spread along x and y.

**Classes** are those of the views a model was trained on; the shipped model's are dtpipe's ten
procedural kinds (`dtpipe.synth.shapes.ALL_KINDS`). `predict` gives the most likely class and its probability (the mean of the
ensemble's softmax); below the model's `min_score` the label is `UNKNOWN`.

**The network** is an ensemble of small MLPs (features standardised, two hidden layers, ReLU),
trained by `train` with PyTorch and evaluated here in numpy, so classifying needs no torch. The
model is one JSON file: classes, standardisation, each member's weights, `min_score`, and how it
was trained.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dtpipe.errors import BadInput
from dtpipe.stages._boxes import upright_box

FORMAT = 1
SAMPLE = 2048  # points a feature vector is computed from
NEIGHBOURS = 12  # of each point, for its local surface
TRIM = 0.01  # share of the points left outside the box on each side: stray returns stretch no box
UNKNOWN = "unknown"
MAX_BYTES = 64 << 20  # a model file; the shipped one is 0.4 MB
SHIPPED = Path(__file__).with_name("classes.json")  # the model shipped with dtpipe


def upright(points: np.ndarray) -> np.ndarray:
    """`points` (n, 3) in the frame of their upright box (`TRIM` of the points outside each side):
    (n, 3) with x along the footprint's long side, x and y from the rectangle's centre, z from the
    lowest point."""
    box = upright_box(points, TRIM)
    a = np.radians(box["yaw_deg"])
    c, s = np.cos(a), np.sin(a)
    d = points.astype(np.float64) - [box["center"][0], box["center"][1], points[:, 2].min()]
    return np.stack([d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c, d[:, 2]], 1)


def _hist(x: np.ndarray, bins: int, lo: float = 0.0, hi: float = 1.0) -> np.ndarray:
    h = np.histogram(np.clip(x, lo, hi - 1e-9), bins, (lo, hi))[0]
    return h / max(len(x), 1)


def _local(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per point: |normal z| and the eigenvalues (ascending, summing to 1) of its neighbourhood."""
    import open3d as o3d

    tree = o3d.geometry.KDTreeFlann(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)))
    k = min(NEIGHBOURS, len(p))
    nb = np.array([np.asarray(tree.search_knn_vector_3d(q, k)[1]) for q in p])
    q = p[nb] - p[nb].mean(1, keepdims=True)
    w, v = np.linalg.eigh(np.einsum("nki,nkj->nij", q, q))
    w = np.clip(w, 0, None)
    return np.abs(v[:, 2, 0]), w / np.maximum(w.sum(1, keepdims=True), 1e-18)


def _circle(xy: np.ndarray, half_width: float) -> list[float]:
    """Residual / radius, radius / half the box width and sector cover of the circle fitted to xy."""
    if len(xy) < 8:
        return [1.0, 0.0, 0.0]
    a = np.c_[2 * xy, np.ones(len(xy))]
    sol = np.linalg.lstsq(a, (xy**2).sum(1), rcond=None)[0]
    c, r = sol[:2], np.sqrt(max(sol[2] + sol[:2] @ sol[:2], 1e-12))
    d = np.hypot(*(xy - c).T)
    sectors = np.unique(((np.arctan2(*(xy - c).T[::-1]) + np.pi) / (2 * np.pi) * 16).astype(int) % 16)
    return [min(float(np.std(d) / r), 1.0), min(float(r / max(half_width, 1e-6)), 4.0), len(sectors) / 16]


def features(points: np.ndarray) -> np.ndarray:
    """Shape features (N_FEATURES,) float64 of an object's points (n >= 4, 3), in metres, Z up."""
    pts = np.asarray(points, np.float64)
    if len(pts) > SAMPLE:
        pts = pts[np.random.default_rng(0).choice(len(pts), SAMPLE, replace=False)]
    p = upright(pts)
    lo, hi = np.quantile(p, TRIM, axis=0), np.quantile(p, 1 - TRIM, axis=0)
    size = np.maximum(hi - lo, 1e-3)
    length, width, height = size
    u = np.abs(p[:, 0] - (lo[0] + hi[0]) / 2) / (length / 2)
    v = np.abs(p[:, 1] - (lo[1] + hi[1]) / 2) / (width / 2)
    z = (p[:, 2] - lo[2]) / height
    nz, ev = _local(p)
    variation = ev[:, 0]
    linear = (ev[:, 2] - ev[:, 1]) > 0.8
    flat = variation < 0.01
    level = flat & (nz > 0.9)
    mid = (z > 0.3) & (z < 0.7)
    out = [np.log(size), [width / length, height / length], _hist(z, 8), _hist(u, 4), _hist(v, 4),
           _hist(np.hypot(u, v), 5, 0.0, 1.5), _circle(p[mid, :2] if mid.sum() >= 8 else p[:, :2], width / 2),
           _hist(nz, 4), [variation.mean() * 3, linear.mean(), flat.mean()], _hist(z[level], 8) * level.mean()]  # fmt: skip
    for q in range(4):
        band = (z >= q / 4) & ((z < (q + 1) / 4) | (q == 3))
        if not band.any():
            out.append([0.0, 0.0, 0.0])
            continue
        cells = np.unique(
            np.minimum((u[band] * 3).astype(int), 2) * 3 + np.minimum((v[band] * 3).astype(int), 2)
        )
        spread = np.diff(np.quantile(p[band, :2], [0.02, 0.98], axis=0), axis=0)[0] / size[:2]
        out.append([len(cells) / 9, *np.minimum(spread, 1.5)])
    return np.concatenate([np.ravel(x) for x in out]).astype(np.float64)


N_FEATURES = 5 + 8 + 4 + 4 + 5 + 3 + 4 + 3 + 8 + 12


@dataclass(frozen=True)
class Classifier:
    """An ensemble of MLPs over `features`; see the module docstring."""

    classes: tuple[str, ...]
    mean: np.ndarray  # (N_FEATURES,)
    std: np.ndarray  # (N_FEATURES,)
    # per member, per layer: W (out, in) and b (out,)
    members: tuple[tuple[tuple[np.ndarray, np.ndarray], ...], ...]
    min_score: float = 0.5
    trained: dict = field(default_factory=dict)

    def probabilities(self, feats: np.ndarray) -> np.ndarray:
        """(n, N_FEATURES) features -> (n, classes) probabilities, the members' mean."""
        x0 = (np.atleast_2d(feats) - self.mean) / self.std
        total = 0.0
        for layers in self.members:
            x = x0
            for k, (w, b) in enumerate(layers):
                x = x @ w.T + b
                if k < len(layers) - 1:
                    x = np.maximum(x, 0.0)
            e = np.exp(x - x.max(1, keepdims=True))
            total = total + e / e.sum(1, keepdims=True)
        return total / len(self.members)

    def predict(self, points: np.ndarray) -> tuple[str, float, dict[str, float]]:
        """The class of one object's points (n, 3): (label or UNKNOWN, its probability, every class's)."""
        p = self.probabilities(features(points))[0]
        best = int(np.argmax(p))
        label = self.classes[best] if p[best] >= self.min_score else UNKNOWN
        return label, float(p[best]), {c: float(x) for c, x in zip(self.classes, p, strict=True)}

    def to_json(self) -> dict:
        return {"format": FORMAT, "classes": list(self.classes), "min_score": self.min_score,
                "features": N_FEATURES, "mean": _r(self.mean), "std": _r(self.std),
                "members": [[{"w": _r(w), "b": _r(b)} for w, b in m] for m in self.members],
                "trained": self.trained}  # fmt: skip

    def save(self, path: str | Path) -> Path:
        from dtpipe.atomic import write_atomic

        path = Path(path)
        write_atomic(path, (json.dumps(self.to_json(), separators=(",", ":")) + "\n").encode())
        return path

    @classmethod
    def load(cls, path: str | Path) -> Classifier:
        """Read a model file; BadInput naming it when it is not one of this format."""
        path = Path(path)
        try:
            if path.stat().st_size > MAX_BYTES:
                raise ValueError(f"{path.stat().st_size:,} bytes, over {MAX_BYTES:,}")
            doc = json.loads(path.read_text())
            if doc.get("format") != FORMAT or doc.get("features") != N_FEATURES:
                raise ValueError(f"format {doc.get('format')!r} with {doc.get('features')!r} features")
            members = tuple(tuple((np.asarray(ly["w"], float), np.asarray(ly["b"], float)) for ly in m)
                            for m in doc["members"])  # fmt: skip
            model = cls(tuple(doc["classes"]), np.asarray(doc["mean"], float), np.asarray(doc["std"], float),
                        members, float(doc["min_score"]), dict(doc.get("trained", {})))  # fmt: skip
            arrays = [model.mean, model.std, *(a for m in members for layer in m for a in layer)]
            if not all(np.isfinite(a).all() for a in arrays) or not (model.std > 0).all():
                raise ValueError("weights that are not finite, or a standard deviation <= 0")
            model.probabilities(model.mean)  # shapes agree
        except (OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError, OverflowError) as e:
            raise BadInput(str(path), f"not a dtpipe classifier ({e})",
                           expected=f"format {FORMAT}, {N_FEATURES} features",
                           fix="pass a file `dtpipe train-classifier` wrote") from None  # fmt: skip
        return model


def _r(a: np.ndarray) -> list:
    return np.round(np.asarray(a, float), 6).tolist()


def train(
    feats: np.ndarray,
    labels: Sequence[str],
    *,
    members: int = 5,
    hidden: int = 64,
    epochs: int = 300,
    seed: int = 0,
    min_score: float = 0.5,
    trained: dict | None = None,
    progress: Callable[[int, int], object] | None = None,
) -> Classifier:
    """Fit an ensemble to features (n, N_FEATURES) and their labels (n,): each member from its own
    seed on the whole set (AdamW, weight decay 1e-3, label smoothing 0.05, full batches)."""
    import torch

    classes = tuple(sorted(set(labels)))
    y = torch.tensor([classes.index(c) for c in labels])
    mean, std = feats.mean(0), feats.std(0) + 1e-6
    x = torch.tensor((feats - mean) / std, dtype=torch.float32)
    weights = 1.0 / torch.bincount(y, minlength=len(classes)).float()  # classes count alike
    out = []
    for m in range(members):
        torch.manual_seed(seed * 1000 + m)
        net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], hidden), torch.nn.ReLU(), torch.nn.Dropout(0.1),
                                  torch.nn.Linear(hidden, hidden), torch.nn.ReLU(), torch.nn.Dropout(0.1),
                                  torch.nn.Linear(hidden, len(classes)))  # fmt: skip
        opt = torch.optim.AdamW(net.parameters(), lr=3e-3, weight_decay=1e-3)
        loss_fn = torch.nn.CrossEntropyLoss(weight=weights / weights.mean(), label_smoothing=0.05)
        for epoch in range(epochs):
            opt.zero_grad()
            loss_fn(net(x), y).backward()
            opt.step()
            if progress is not None:
                progress(m * epochs + epoch + 1, members * epochs)
        net.eval()
        lin = [ly for ly in net if isinstance(ly, torch.nn.Linear)]
        out.append(
            tuple((ly.weight.detach().double().numpy(), ly.bias.detach().double().numpy()) for ly in lin)
        )
    return Classifier(classes, mean, std, tuple(out), min_score, dict(trained or {}))


def training_set(
    folders: Sequence[str | Path],
    *,
    per_object: int = 6,
    seed: int = 0,
    progress: Callable[[int, int], object] | None = None,
) -> tuple[np.ndarray, list[str], list[str]]:
    """Features of objects as scans catch them, from folders of `dtpipe synth objects` views.

    Each object gives `per_object` samples: 1 to 4 of its views merged (one station or several),
    half of them thinned to 150-2048 points (far or small objects), up to 3 % of the points moved by
    6 cm (the mixed pixels denoise leaves), turned to a random yaw and moved (the features must not
    care). Returns (features (n, N_FEATURES), classes (n,), objects (n,)),
    an object named `<folder>/<object>`."""
    objects: dict[str, tuple[str, list[Path]]] = {}
    for folder in map(Path, folders):
        try:
            doc = json.loads((folder / "index.json").read_text())
            pairs = doc["pairs"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise BadInput(f"{folder}/index.json", f"not a data set of views ({e})",
                           fix="make one with `dtpipe synth objects`") from None  # fmt: skip
        for p in pairs:
            name = f"{folder.name}/{p['object']}"
            objects.setdefault(name, (str(p["class"]), []))[1].append(folder / p["partial"])
    rng = np.random.default_rng(seed)
    feats, labels, names = [], [], []
    for done, (name, (label, files)) in enumerate(sorted(objects.items()), 1):
        views = [np.load(f).astype(np.float64) for f in files]
        for k in range(per_object):
            pick = rng.choice(len(views), 1 + k % min(4, len(views)), replace=False)
            pts = np.concatenate([views[i] for i in pick])
            if rng.random() < 0.5:
                pts = pts[rng.choice(len(pts), min(int(rng.integers(150, 2049)), len(pts)), replace=False)]
            stray = rng.random(len(pts)) < rng.uniform(0, 0.03)  # mixed pixels denoise left
            pts[stray] += rng.normal(0, 0.06, (int(stray.sum()), 3))
            a = rng.uniform(0, 2 * np.pi)
            c, s = np.cos(a), np.sin(a)
            pts = pts @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + [*rng.uniform(-20, 20, 2), 0.0]
            feats.append(features(pts))
            labels.append(label)
            names.append(name)
        if progress is not None:
            progress(done, len(objects))
    return np.array(feats).reshape(-1, N_FEATURES), labels, names
