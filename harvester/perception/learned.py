"""The learned detector: a compact instance segmenter in plain ``torch``.

:class:`BerryNet` is a small U-Net (five levels, 16 to 96 channels, about 0.2 M
parameters) that looks at the RGB image downscaled by :attr:`ModelMeta.scale` (0.25 by
default: 320x180 for a 1280x720 frame) and predicts, per pixel of that image,

* ``fg``: the logit of "this pixel shows a ripe berry";
* ``centre``: the logit of a heat map peaking at each berry's centre (the centroid of its
  visible pixels);
* ``offset``: the vector from the pixel to the centre of its berry, in units of
  :data:`OFFSET_UNIT` pixels.

:func:`decode` turns these into instances the way Panoptic-DeepLab does: the heat map's
local maxima are the berries, and every foreground pixel joins the centre its offset vote
lands nearest to. That separates touching berries without any colour rule, and a berry cut
in two by a leaf is still one instance, since both parts vote for one centre.
:class:`LearnedDetector` upsamples the instances to the frame and returns
:class:`~harvester.perception.detector.Detection` s through the same Protocol as the colour
detector. Weights load with ``torch.load(..., weights_only=True)``; the shipped file is
:data:`SHIPPED_WEIGHTS`. Nothing is ever downloaded.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from harvester.errors import DataError, UserError
from harvester.hardware import RGBDFrame
from harvester.perception.detector import Detection

#: The weights shipped in the package (trained by ``harvester train-detector``; the seed and
#: the command are in the file's metadata).
SHIPPED_WEIGHTS = Path(__file__).with_name("weights") / "berry_seg.pt"

#: Offsets are predicted in units of this many pixels of the network's input image.
OFFSET_UNIT = 8.0

#: Format tag of a weights file.
WEIGHTS_FORMAT = "harvester-berrynet"
WEIGHTS_VERSION = 1


class WeightsError(DataError):
    """A weights file that cannot be used (missing, corrupt or of another format)."""


@dataclass(frozen=True)
class ModelMeta:
    """What a weights file says about its model."""

    #: Network input size over frame size.
    scale: float = 0.25
    #: Channels of the five U-Net levels.
    widths: tuple[int, ...] = (16, 24, 48, 64, 96)
    #: How the weights were made (command, seed, data, metrics); free-form.
    trained: tuple[tuple[str, str], ...] = ()


def _block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


def _single(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class BerryNet(nn.Module):
    """A small U-Net with a four-channel head: ``fg``, ``centre``, ``offset`` (2)."""

    #: The input's height and width must be multiples of this.
    MULTIPLE = 16

    def __init__(self, widths: tuple[int, ...] = ModelMeta.widths) -> None:
        super().__init__()
        if len(widths) != 5:
            raise ValueError(f"BerryNet needs five level widths, got {widths}")
        c = widths
        self.enc = nn.ModuleList(
            [_block(3, c[0])] + [_block(c[i - 1], c[i]) for i in range(1, 5)]
        )
        self.dec = nn.ModuleList([_single(c[i + 1] + c[i], c[i]) for i in range(4)])
        self.head = nn.Conv2d(c[0], 4, 1)
        # Start with few berry centres (the prior of a sparse heat map).
        nn.init.constant_(self.head.bias, 0.0)
        with torch.no_grad():
            self.head.bias[1] = -4.0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for i, enc in enumerate(self.enc):
            if i > 0:
                x = F.max_pool2d(x, 2)
            x = enc(x)
            skips.append(x)
        for i in range(3, -1, -1):
            x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
            x = self.dec[i](torch.cat([x, skips[i]], dim=1))
        return self.head(x)


#: Per-channel mean and spread used to normalise the RGB input.
_MEAN = torch.tensor([0.45, 0.42, 0.40]).view(1, 3, 1, 1)
_STD = torch.tensor([0.25, 0.25, 0.25]).view(1, 3, 1, 1)


def network_size(height: int, width: int, scale: float) -> tuple[int, int]:
    """The network input's ``(height, width)`` for a frame: ``scale`` times the frame, each
    rounded to a whole pixel (the image is padded up to a multiple of
    :attr:`BerryNet.MULTIPLE` afterwards)."""
    return max(1, round(height * scale)), max(1, round(width * scale))


def to_input(rgb_small: np.ndarray) -> torch.Tensor:
    """A batch of ``(N, H, W, 3)`` (or one ``(H, W, 3)``) uint8 images as the network's
    normalised, padded float input."""
    arr = np.asarray(rgb_small)
    if arr.ndim == 3:
        arr = arr[None]
    x = torch.from_numpy(np.ascontiguousarray(arr)).permute(0, 3, 1, 2).float() / 255.0
    x = (x - _MEAN) / _STD
    h, w = x.shape[-2:]
    m = BerryNet.MULTIPLE
    return F.pad(x, (0, (-w) % m, 0, (-h) % m), mode="replicate")


@dataclass(frozen=True)
class DecodeParams:
    """How :func:`decode` turns the network's maps into instances."""

    fg_threshold: float = 0.5
    centre_threshold: float = 0.3
    #: A centre must be the highest heat within this window (pixels of the input image).
    peak_window: int = 5
    #: Instances smaller than this many input-image pixels are dropped.
    min_area: int = 20


def decode(
    fg_prob: np.ndarray, heat: np.ndarray, offset: np.ndarray, params: DecodeParams
) -> tuple[np.ndarray, np.ndarray]:
    """Instances from the network's maps (all ``(H, W)``, ``offset`` ``(2, H, W)`` as
    ``(dy, dx)`` in input pixels): a ``(H, W)`` int32 label image (0: none, ``k``: the
    ``k``-th instance) and each instance's peak heat (``scores[k - 1]``). Pure."""
    h, w = fg_prob.shape
    win = np.ones((params.peak_window, params.peak_window), np.uint8)
    peaks = (heat >= cv2.dilate(heat.astype(np.float32), win)) & (
        heat >= params.centre_threshold
    )
    fg = fg_prob >= params.fg_threshold
    peaks &= cv2.dilate(fg.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    labels = np.zeros((h, w), np.int32)
    pv, pu = np.nonzero(peaks)
    if len(pv) == 0 or not fg.any():
        return labels, np.zeros(0, np.float32)
    vs, us = np.nonzero(fg)
    votes_v = vs + offset[0, vs, us]
    votes_u = us + offset[1, vs, us]
    d2 = (votes_v[:, None] - pv[None, :]) ** 2 + (votes_u[:, None] - pu[None, :]) ** 2
    owner = np.argmin(d2, axis=1)
    areas = np.bincount(owner, minlength=len(pv))
    keep = np.flatnonzero(areas >= params.min_area)
    relabel = np.zeros(len(pv), np.int32)
    relabel[keep] = np.arange(1, len(keep) + 1)
    labels[vs, us] = relabel[owner]
    return labels, heat[pv[keep], pu[keep]].astype(np.float32)


def save_weights(path: Path, model: BerryNet, meta: ModelMeta) -> None:
    """Write ``model``'s weights and ``meta`` (loadable with ``weights_only=True``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to("cpu").clone() for k, v in model.state_dict().items()}
    m = asdict(meta)
    m["widths"] = list(meta.widths)
    m["trained"] = [[str(k), str(v)] for k, v in meta.trained]  # plain strings only
    torch.save(
        {"format": WEIGHTS_FORMAT, "version": WEIGHTS_VERSION, "meta": m, "state_dict": state},
        path,
    )


def load_weights(path: Path | str, device: str = "cpu") -> tuple[BerryNet, ModelMeta]:
    """The model in a weights file, in eval mode on ``device``. Raises :class:`WeightsError`
    naming the file for anything that is not a usable weights file."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{path}: no such weights file")
    try:
        blob: Any = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise WeightsError(
            f"{path}: not a torch weights file ({type(exc).__name__}: {exc})"
        ) from None
    if not isinstance(blob, dict) or blob.get("format") != WEIGHTS_FORMAT:
        raise WeightsError(f"{path}: not a {WEIGHTS_FORMAT} weights file")
    if blob.get("version") != WEIGHTS_VERSION:
        raise WeightsError(
            f"{path}: weights version {blob.get('version')!r}, this build reads "
            f"{WEIGHTS_VERSION}"
        )
    m = blob.get("meta", {})
    try:
        meta = ModelMeta(
            scale=float(m["scale"]),
            widths=tuple(int(c) for c in m["widths"]),
            trained=tuple((str(k), str(v)) for k, v in m.get("trained", [])),
        )
        model = BerryNet(meta.widths)
        model.load_state_dict(blob["state_dict"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise WeightsError(f"{path}: weights do not fit the model ({exc})") from None
    if not 0.05 <= meta.scale <= 1.0:
        raise WeightsError(f"{path}: input scale {meta.scale} outside [0.05, 1]")
    model.eval()
    return model.to(device), meta


def pick_device(name: str = "auto") -> str:
    """``cuda`` when asked for (or ``auto`` and available), else ``cpu``."""
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("perception.detector_device: 'cuda' asked for but no CUDA device")
    return name


class LearnedDetector:
    """Ripe berries found by :class:`BerryNet` (see the module docstring)."""

    def __init__(
        self,
        weights: Path | str | None = None,
        device: str = "auto",
        params: DecodeParams | None = None,
        min_area_px: int = 0,
    ) -> None:
        self.device = pick_device(device)
        self.model, self.meta = load_weights(weights or SHIPPED_WEIGHTS, self.device)
        self.params = params or DecodeParams()
        self.min_area_px = min_area_px

    @classmethod
    def from_model(
        cls, model: BerryNet, meta: ModelMeta, params: DecodeParams | None = None,
        min_area_px: int = 0,
    ) -> LearnedDetector:
        """A detector around a model in memory (training evaluates with this)."""
        self = cls.__new__(cls)
        self.device = next(model.parameters()).device.type
        self.model, self.meta = model.eval(), meta
        self.params = params or DecodeParams()
        self.min_area_px = min_area_px
        return self

    def maps(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The network's ``fg`` probability, centre heat and offsets (input pixels) at the
        network's input size for one full-size RGB image."""
        h, w = rgb.shape[:2]
        sh, sw = network_size(h, w, self.meta.scale)
        small = cv2.resize(rgb, (sw, sh), interpolation=cv2.INTER_AREA)
        with torch.inference_mode():
            out = self.model(to_input(small).to(self.device))[0, :, :sh, :sw].float().cpu()
        fg = torch.sigmoid(out[0]).numpy()
        heat = torch.sigmoid(out[1]).numpy()
        offset = (out[2:4] * OFFSET_UNIT).numpy()
        return fg, heat, offset

    def detect(self, frame: RGBDFrame) -> list[Detection]:
        """Detections, best first."""
        rgb = np.asarray(frame.rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"RGB image must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        fg, heat, offset = self.maps(rgb)
        labels, scores = decode(fg, heat, offset, self.params)
        return instances_to_detections(labels, scores, fg, rgb.shape[:2], self.min_area_px,
                                       self.params.fg_threshold)


def instances_to_detections(
    labels: np.ndarray,
    scores: np.ndarray,
    fg_prob: np.ndarray,
    frame_shape: tuple[int, int],
    min_area_px: int = 0,
    fg_threshold: float = 0.5,
) -> list[Detection]:
    """Full-size detections from a small label image: the foreground probability is
    upsampled smoothly and thresholded, and each full-size pixel takes the label of the
    small pixel it falls in (labels grown by one pixel so the smooth edge has one)."""
    height, width = frame_shape
    n = len(scores)
    if n == 0:
        return []
    grown = cv2.dilate(labels.astype(np.uint16), np.ones((3, 3), np.uint8))
    filled = np.where(labels > 0, labels, grown).astype(np.uint16)
    out: list[Detection] = []
    sh, sw = labels.shape
    fy, fx = height / sh, width / sw
    for k in range(1, n + 1):
        vs, us = np.nonzero(filled == k)
        if len(vs) == 0:
            continue
        v0, v1 = int(vs.min() * fy), min(height, int(np.ceil((vs.max() + 1) * fy)))
        u0, u1 = int(us.min() * fx), min(width, int(np.ceil((us.max() + 1) * fx)))
        # Sample the small maps at the crop's full-size pixel centres.
        yy = ((np.arange(v0, v1) + 0.5) / fy - 0.5).astype(np.float32)
        xx = ((np.arange(u0, u1) + 0.5) / fx - 0.5).astype(np.float32)
        map_x, map_y = np.meshgrid(xx, yy)
        prob = cv2.remap(fg_prob.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
        lab = cv2.remap(filled, np.round(map_x), np.round(map_y), cv2.INTER_NEAREST,
                        borderMode=cv2.BORDER_REPLICATE)
        mask = (prob >= fg_threshold) & (lab == k)
        area = int(np.count_nonzero(mask))
        if area == 0 or area < min_area_px:
            continue
        rows, cols = np.nonzero(mask)
        r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
        score = float(np.sqrt(scores[k - 1] * prob[mask].mean()))
        out.append(
            Detection((u0 + int(c0), v0 + int(r0), u0 + int(c1), v0 + int(r1)),
                      mask[r0:r1, c0:c1], score)
        )
    out.sort(key=lambda d: (-d.score, -d.area))
    return out
