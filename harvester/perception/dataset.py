"""Labelled images for the learned detector: the folder format, simulated frames, and the
training targets.

The folder format (``docs/dataset.md``)::

    DIR/
      dataset.json          optional: {"format": "harvester-berry-instances", "version": 1, ...}
      rgb/NAME.png          8-bit RGB image
      masks/NAME.png        16-bit (or 8-bit) one-channel image of the same size:
                            0 = not a ripe berry, k > 0 = ripe berry instance k
      depth/NAME.png        optional: 16-bit depth in millimetres (0 = none)

Images and masks pair up by ``NAME``. ``harvester sim dataset`` writes simulated frames in
this format (:mod:`sim_drivers.dataset`; it adds ``visible/NAME.json``: each instance's
visible fraction, which only a simulator knows); any labelling tool that exports instance-id
PNGs makes the same.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from harvester.errors import DataError

DATASET_FORMAT = "harvester-berry-instances"
DATASET_VERSION = 1



class DatasetError(DataError):
    """A dataset folder that cannot be read, naming the file and the problem."""


@dataclass(frozen=True, eq=False)
class Sample:
    """One labelled image: RGB, the instance image (0 = none), the depth [m] if known and,
    for simulated frames, each instance's visible fraction (visible pixels over its
    unoccluded pixels)."""

    name: str
    rgb: np.ndarray
    instances: np.ndarray
    visible: dict[int, float] = field(default_factory=dict)
    depth: np.ndarray | None = None


# ----- the folder format ---------------------------------------------------------------


def write_sample(root: Path, sample: Sample) -> None:
    """Add one sample to a dataset folder."""
    for sub in ("rgb", "masks"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(root / "rgb" / f"{sample.name}.png"), sample.rgb[:, :, ::-1])
    cv2.imwrite(str(root / "masks" / f"{sample.name}.png"), sample.instances.astype(np.uint16))
    if sample.depth is not None:
        (root / "depth").mkdir(exist_ok=True)
        mm = np.nan_to_num(sample.depth * 1000.0, nan=0.0, posinf=0.0, neginf=0.0)
        cv2.imwrite(str(root / "depth" / f"{sample.name}.png"),
                    np.clip(np.round(mm), 0, 65535).astype(np.uint16))
    if sample.visible:
        (root / "visible").mkdir(exist_ok=True)
        (root / "visible" / f"{sample.name}.json").write_text(
            json.dumps({str(k): round(v, 4) for k, v in sorted(sample.visible.items())})
        )


def write_dataset(root: Path, samples: Iterable[Sample], source: str) -> int:
    """Write ``samples`` into ``root`` with its ``dataset.json``; the number written."""
    root.mkdir(parents=True, exist_ok=True)
    n = 0
    for sample in samples:
        write_sample(root, sample)
        n += 1
    (root / "dataset.json").write_text(
        json.dumps(
            {"format": DATASET_FORMAT, "version": DATASET_VERSION, "frames": n,
             "source": source},
            indent=2,
        )
        + "\n"
    )
    return n


def dataset_names(root: Path) -> list[str]:
    """The sample names of a dataset folder, sorted; every image must have its mask."""
    if not root.is_dir():
        raise DatasetError(f"{root}: no such dataset folder")
    meta = root / "dataset.json"
    if meta.exists():
        try:
            info = json.loads(meta.read_text())
        except json.JSONDecodeError as exc:
            raise DatasetError(f"{meta}: not JSON ({exc})") from None
        if info.get("format") != DATASET_FORMAT:
            raise DatasetError(f"{meta}: format is {info.get('format')!r}, "
                               f"expected {DATASET_FORMAT!r}")
        if info.get("version") != DATASET_VERSION:
            raise DatasetError(f"{meta}: version {info.get('version')!r}, this build reads "
                               f"{DATASET_VERSION}")
    rgb_dir, mask_dir = root / "rgb", root / "masks"
    if not rgb_dir.is_dir():
        raise DatasetError(f"{root}: no rgb/ folder (see docs/dataset.md)")
    names = sorted(p.stem for p in rgb_dir.glob("*.png"))
    if not names:
        raise DatasetError(f"{rgb_dir}: no .png images")
    for name in names:
        if not (mask_dir / f"{name}.png").is_file():
            raise DatasetError(f"{mask_dir / (name + '.png')}: missing (the mask of "
                               f"rgb/{name}.png)")
    return names


def read_sample(root: Path, name: str) -> Sample:
    """One sample of a dataset folder, checked."""
    rgb_path, mask_path = root / "rgb" / f"{name}.png", root / "masks" / f"{name}.png"
    bgr = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DatasetError(f"{rgb_path}: not a readable image")
    mask = cv2.imread(str(mask_path), cv2.IMREAD_UNCHANGED)
    if mask is None:
        raise DatasetError(f"{mask_path}: not a readable image")
    if mask.ndim != 2 or mask.dtype not in (np.uint8, np.uint16):
        raise DatasetError(f"{mask_path}: must be a one-channel 8- or 16-bit image of "
                           f"instance ids, got shape {mask.shape} {mask.dtype}")
    if mask.shape != bgr.shape[:2]:
        raise DatasetError(f"{mask_path}: {mask.shape[1]}x{mask.shape[0]} does not match "
                           f"its image's {bgr.shape[1]}x{bgr.shape[0]}")
    visible: dict[int, float] = {}
    vis_path = root / "visible" / f"{name}.json"
    if vis_path.is_file():
        try:
            visible = {int(k): float(v) for k, v in json.loads(vis_path.read_text()).items()}
        except (json.JSONDecodeError, ValueError, AttributeError) as exc:
            raise DatasetError(
                f"{vis_path}: not a {{id: fraction}} JSON object ({exc})"
            ) from None
    depth = None
    depth_path = root / "depth" / f"{name}.png"
    if depth_path.is_file():
        raw = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.shape != mask.shape or raw.dtype != np.uint16:
            raise DatasetError(f"{depth_path}: must be a 16-bit one-channel image in mm of "
                               f"the image's size")
        depth = raw.astype(np.float32) / 1000.0
    return Sample(name, np.ascontiguousarray(bgr[:, :, ::-1]), mask.astype(np.uint16), visible,
                  depth)


def read_dataset(root: Path) -> list[Sample]:
    return [read_sample(root, name) for name in dataset_names(root)]


# ----- training targets ----------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Targets:
    """What the network should predict for one image at its input size."""

    rgb: np.ndarray  # (h, w, 3) uint8
    fg: np.ndarray  # (h, w) float32 in {0, 1}
    heat: np.ndarray  # (h, w) float32 in [0, 1], 1 at each centre
    offset: np.ndarray  # (2, h, w) float32, (dy, dx) to the centre in input pixels
    centres: np.ndarray  # (K, 2) float32 (v, u) in input pixels


def make_targets(sample: Sample, scale: float, sigma: float = 1.5) -> Targets:
    """The training targets of ``sample`` at ``scale``: the image area-averaged, the
    instance image by nearest pixel, each instance's centre the centroid of its pixels at
    full size, a Gaussian of ``sigma`` input pixels at each centre. Pure."""
    from harvester.perception.learned import network_size

    h, w = network_size(*sample.instances.shape, scale)
    rgb = cv2.resize(sample.rgb, (w, h), interpolation=cv2.INTER_AREA)
    lab = cv2.resize(sample.instances, (w, h), interpolation=cv2.INTER_NEAREST)
    fy, fx = h / sample.instances.shape[0], w / sample.instances.shape[1]
    ids = [int(i) for i in np.unique(sample.instances) if i > 0]
    heat = np.zeros((h, w), np.float32)
    offset = np.zeros((2, h, w), np.float32)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
    centres = []
    for k in ids:
        rows, cols = np.nonzero(sample.instances == k)
        cv_, cu = (rows.mean() + 0.5) * fy - 0.5, (cols.mean() + 0.5) * fx - 0.5
        centres.append((cv_, cu))
        heat = np.maximum(heat, np.exp(-((vv - cv_) ** 2 + (uu - cu) ** 2) / (2 * sigma**2)))
        own = lab == k
        pv, pu = round(cv_), round(cu)
        if 0 <= pv < h and 0 <= pu < w:
            heat[pv, pu] = 1.0  # the centre's pixel is the one positive of the heat map
        offset[0][own] = cv_ - vv[own]
        offset[1][own] = cu - uu[own]
    return Targets(
        rgb=rgb,
        fg=(lab > 0).astype(np.float32),
        heat=heat.astype(np.float32),
        offset=offset,
        centres=np.array(centres, np.float32).reshape(-1, 2),
    )
