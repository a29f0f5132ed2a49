"""The SAM segmenter: Segment Anything (the paper's choice), prompted by the prior's pixel.

:func:`load_sam` builds a SAM model through the published ``segment-anything`` package
and loads its weights from a checkpoint file the user names in :class:`SamConfig`;
nothing is ever downloaded (the workstation has no network, and a model that appears
from a hub is not one anybody validated). :class:`SamSegmenter` then segments the
slot's opening:

1. the image embedding of the frame's colour image (``SamPredictor.set_image``, the
   expensive part: cached while the same image is segmented again);
2. one foreground point prompt at the prior's pixel; SAM returns one mask, or three
   (``multimask``: whole, part, sub-part: a single click is ambiguous, and the opening,
   the collar around it and the whole tube are all "objects" under that click);
3. of each mask, the connected piece that contains the prompt pixel, holes filled (a
   mask may hold stray blobs elsewhere; the slot is the piece under the click);
4. the plausible ones kept: area vs the expected opening's pi r^2 and roundness, as
   :mod:`cvfd.perception.classical` judges them; the one with the best predicted IoU
   wins.

torch and segment-anything are an optional extra (``pip install -e .[sam]``): this
module imports them only inside :func:`load_sam`, so that it imports (and cvfd runs
with the classical segmenter) without them.

Pixel coordinates are ``[u, v]`` (column, row), pixel centres at integers: SAM's point
prompts are ``(x, y)`` in pixels with the same convention.
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from cvfd.errors import ConfigError, PerceptionError
from cvfd.hal.types import RgbdFrame
from cvfd.perception.classical import MIN_EXPECTED_RADIUS_PX, fill_holes, roundness_of
from cvfd.perception.types import SegmentationResult

#: The model types of segment-anything's ``sam_model_registry`` cvfd accepts, each with
#: the checkpoint Meta published for it (named in messages, never fetched).
STANDARD_MODEL_TYPES = {
    "vit_h": "sam_vit_h_4b8939.pth",
    "vit_l": "sam_vit_l_0b3195.pth",
    "vit_b": "sam_vit_b_01ec64.pth",
}
#: A model of an architecture given field by field in :class:`SamArchitecture`.
CUSTOM_MODEL_TYPE = "custom"
#: What to do when torch or segment-anything is missing.
INSTALL_HINT = "install the optional 'sam' extra: pip install -e .[sam] (torch, torchvision, segment-anything)"
#: The depth must show something within this many expected radii of the prompt: a mask
#: without depth gives no pose, so a blind frame is refused before the costly embedding.
DEPTH_CHECK_RADII = 2.5
#: torch.load's refusal of a file that is not plain tensors, and where its detail starts.
WEIGHTS_ONLY_REFUSAL = "Weights only load failed"
WEIGHTS_ONLY_DETAIL = "WeightsUnpickler error:"
#: How many offending keys a checkpoint-mismatch message lists per kind.
MAX_KEYS_LISTED = 3


@dataclass(frozen=True)
class SamArchitecture:
    """The architecture of a ``custom`` SAM: the arguments of
    ``segment_anything.modeling``'s classes. Defaults are ``vit_b``'s (as in
    ``segment_anything.build_sam``), so a variant names only what differs.

    Attributes
    ----------
    image_size : int
        Side (px) of the encoder's square input: the predictor resizes the image's
        longest side to it (``ResizeLongestSide``) and pads the rest.
    patch_size : int
        Side (px) of a ViT patch; ``image_size`` must be a multiple of it.
    encoder_embed_dim, encoder_depth, encoder_num_heads : int
        Width, number of blocks and attention heads of the ViT image encoder.
    encoder_global_attn_indexes : tuple of int
        Blocks with global attention (the others attend within windows).
    encoder_window_size : int
        Side (patches) of the attention windows (0: every block global).
    encoder_mlp_ratio : float
        Hidden width of the encoder's MLPs over its embed dim.
    prompt_embed_dim : int
        Channels of the image embedding and of the prompt tokens (the decoder's width).
    mask_in_chans : int
        Hidden channels of the prompt encoder's mask-input branch.
    decoder_depth, decoder_num_heads, decoder_mlp_dim : int
        Blocks, heads and MLP width of the mask decoder's two-way transformer.
    num_multimask_outputs : int
        Masks returned for an ambiguous prompt.
    iou_head_depth, iou_head_hidden_dim : int
        The MLP that predicts each mask's IoU (its score).
    pixel_mean, pixel_std : tuple of 3 float
        RGB normalisation (0-255 scale) the weights were trained with.
    """

    image_size: int = 1024
    patch_size: int = 16
    encoder_embed_dim: int = 768
    encoder_depth: int = 12
    encoder_num_heads: int = 12
    encoder_global_attn_indexes: tuple[int, ...] = (2, 5, 8, 11)
    encoder_window_size: int = 14
    encoder_mlp_ratio: float = 4.0
    prompt_embed_dim: int = 256
    mask_in_chans: int = 16
    decoder_depth: int = 2
    decoder_num_heads: int = 8
    decoder_mlp_dim: int = 2048
    num_multimask_outputs: int = 3
    iou_head_depth: int = 3
    iou_head_hidden_dim: int = 256
    pixel_mean: tuple[float, float, float] = (123.675, 116.28, 103.53)
    pixel_std: tuple[float, float, float] = (58.395, 57.12, 57.375)

    def __post_init__(self) -> None:
        # Checked here rather than left to torch's asserts: those say neither which
        # field is wrong nor why it must be so.
        def fail(why: str) -> None:
            raise ConfigError(f"SAM architecture: {why}")

        positive = (
            "image_size",
            "patch_size",
            "encoder_embed_dim",
            "encoder_depth",
            "encoder_num_heads",
            "prompt_embed_dim",
            "mask_in_chans",
            "decoder_depth",
            "decoder_num_heads",
            "decoder_mlp_dim",
            "num_multimask_outputs",
            "iou_head_depth",
            "iou_head_hidden_dim",
        )
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                fail(f"{name} must be an integer >= 1, got {value!r}")
        if self.image_size % self.patch_size:
            fail(f"image_size {self.image_size} must be a multiple of patch_size {self.patch_size}")
        if self.encoder_embed_dim % self.encoder_num_heads:
            fail(f"encoder_num_heads {self.encoder_num_heads} must divide encoder_embed_dim {self.encoder_embed_dim}")
        # The decoder's cross-attention works at half the width (segment-anything's
        # attention_downsample_rate 2); its upscaling goes down to width / 8 channels.
        if self.prompt_embed_dim % 8 or (self.prompt_embed_dim // 2) % self.decoder_num_heads:
            fail(
                f"prompt_embed_dim {self.prompt_embed_dim} must be a multiple of 8 and of "
                f"2 x decoder_num_heads ({2 * self.decoder_num_heads})"
            )
        if self.mask_in_chans % 4:
            fail(f"mask_in_chans {self.mask_in_chans} must be a multiple of 4")
        if not isinstance(self.encoder_window_size, int) or self.encoder_window_size < 0:
            fail(f"encoder_window_size must be an integer >= 0, got {self.encoder_window_size!r}")
        bad = [i for i in self.encoder_global_attn_indexes if not (isinstance(i, int) and 0 <= i < self.encoder_depth)]
        if bad:
            fail(f"encoder_global_attn_indexes {bad} are not blocks of an encoder of depth {self.encoder_depth}")
        if not (math.isfinite(self.encoder_mlp_ratio) and self.encoder_mlp_ratio > 0.0):
            fail(f"encoder_mlp_ratio must be a finite number > 0, got {self.encoder_mlp_ratio!r}")
        if len(self.pixel_mean) != 3 or len(self.pixel_std) != 3 or min(self.pixel_std) <= 0.0:
            fail("pixel_mean and pixel_std must be 3 numbers (RGB), the std > 0")

    @property
    def image_embedding_size(self) -> int:
        """Side (patches) of the image embedding."""
        return self.image_size // self.patch_size


@dataclass(frozen=True)
class SamConfig:
    """Parameters of :func:`load_sam` and :class:`SamSegmenter`.

    Attributes
    ----------
    checkpoint_path : str
        The weights: a local file (a PyTorch state dict, as Meta publishes them). Never
        downloaded: get the file yourself and name it here.
    model_type : str
        ``"vit_h"``, ``"vit_l"``, ``"vit_b"`` (segment-anything's registry; must match
        the checkpoint) or ``"custom"`` (then :attr:`architecture` says which).
        ``vit_b`` by default: the smallest standard model, the one that runs on a CPU
        in about a second per image.
    architecture : SamArchitecture or None
        Required for ``"custom"``, refused otherwise (the registry fixes the standard
        architectures; a second description could only contradict it).
    device : str
        torch device: ``"cpu"``, ``"cuda"``, ``"cuda:1"``...
    multimask : bool
        Ask SAM for its several masks of an ambiguous prompt (a single click is; the
        opening is usually the smallest of them) instead of one.
    min_area_ratio, max_area_ratio : float
        Plausible area of the opening relative to pi r^2 (r: the expected radius), as
        :class:`~cvfd.perception.classical.ClassicalConfig`: the bore seen at up to
        about 50 deg (0.35 of the disk) up to a near view's 1.8.
    min_axis_ratio, min_fill_ratio : float
        Roundness (as the classical segmenter's): least minor/major axis ratio of the
        ellipse fitted to the mask's outline, least area over that ellipse's area.
    min_score : float
        Least predicted IoU of an accepted mask (SAM's own quality estimate; good
        masks score 0.8-1.0).
    """

    checkpoint_path: str
    model_type: str = "vit_b"
    architecture: SamArchitecture | None = None
    device: str = "cpu"
    multimask: bool = True
    min_area_ratio: float = 0.35
    max_area_ratio: float = 1.8
    min_axis_ratio: float = 0.6
    min_fill_ratio: float = 0.8
    min_score: float = 0.5

    def __post_init__(self) -> None:
        known = (*STANDARD_MODEL_TYPES, CUSTOM_MODEL_TYPE)
        if self.model_type not in known:
            raise ConfigError(f"SAM: model_type must be one of {', '.join(known)}, got {self.model_type!r}")
        if self.model_type == CUSTOM_MODEL_TYPE and self.architecture is None:
            raise ConfigError(
                "SAM: model_type 'custom' needs an architecture (SamArchitecture) describing the checkpoint"
            )
        if self.model_type != CUSTOM_MODEL_TYPE and self.architecture is not None:
            raise ConfigError(
                f"SAM: an architecture is given with model_type {self.model_type!r}, whose architecture "
                "the registry fixes; use model_type 'custom' for a model of your own architecture"
            )
        if not str(self.checkpoint_path).strip():
            raise ConfigError(
                "SAM: checkpoint_path is empty: name the local checkpoint file (weights are never downloaded)"
            )
        for name in ("min_area_ratio", "max_area_ratio", "min_axis_ratio", "min_fill_ratio"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"SAM: {name} must be a finite number > 0, got {value!r}")
        if not self.min_area_ratio < self.max_area_ratio:
            raise ConfigError("SAM: min_area_ratio must be below max_area_ratio")
        if self.min_axis_ratio > 1.0 or self.min_fill_ratio > 1.0:
            raise ConfigError("SAM: min_axis_ratio and min_fill_ratio must be <= 1")
        if not (math.isfinite(self.min_score) and 0.0 <= self.min_score <= 1.0):
            raise ConfigError(f"SAM: min_score must lie in [0, 1], got {self.min_score!r}")


class Predictor(Protocol):
    """What :class:`SamSegmenter` uses of ``segment_anything.SamPredictor``."""

    def set_image(self, image: np.ndarray, image_format: str = "RGB") -> None: ...

    def predict(
        self,
        point_coords: np.ndarray | None = None,
        point_labels: np.ndarray | None = None,
        box: np.ndarray | None = None,
        mask_input: np.ndarray | None = None,
        multimask_output: bool = True,
        return_logits: bool = False,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


# ------------------------------------------------------------------------------ loading


def load_sam(config: SamConfig) -> SamSegmenter:
    """The SAM segmenter of ``config``: the model built through segment-anything (its
    registry for the standard types, its modelling classes for ``custom``), the
    checkpoint's weights loaded onto ``config.device``.

    Raises :class:`~cvfd.errors.ConfigError` (nothing else on purpose) when torch or
    segment-anything is not installed, the device does not exist, the checkpoint file is
    missing, unreadable or corrupt, or its weights are of another architecture."""
    torch, segment_anything = _import_sam()
    path = Path(config.checkpoint_path).expanduser()
    if not path.is_file():
        published = STANDARD_MODEL_TYPES.get(config.model_type)
        example = f" (for {config.model_type}: {published}, published with segment-anything)" if published else ""
        raise ConfigError(
            f"SAM checkpoint {str(path)!r} does not exist or is not a file: cvfd never downloads weights; put the "
            f"checkpoint file{example} on this machine and name it in checkpoint_path"
        )
    device = _device(torch, config.device)
    state = _read_state_dict(torch, path)
    model = _build_model(segment_anything, config)
    _check_state_dict(model.state_dict(), state, path, config)
    try:
        model.load_state_dict(state, strict=True)
    except Exception as e:  # the check above should have caught it: say so plainly anyway
        raise ConfigError(f"SAM checkpoint {str(path)!r} does not fit the {config.model_type} model: {e}") from e
    model.to(device).eval()
    return SamSegmenter(segment_anything.SamPredictor(model), config)


def _import_sam() -> tuple[Any, Any]:
    """(torch, segment_anything), imported now (see the module's description)."""
    try:
        import torch
        import segment_anything
    except Exception as e:  # ImportError, or a torch/torchvision build mismatch at import
        raise ConfigError(
            f"the SAM segmenter needs torch and segment-anything ({type(e).__name__}: {e}); "
            f"{INSTALL_HINT}, or use the classical segmenter"
        ) from e
    return torch, segment_anything


def _device(torch: Any, name: str) -> Any:
    """``torch.device(name)``, refused unless this machine has it."""
    try:
        device = torch.device(name)
    except Exception as e:
        raise ConfigError(f"SAM: device {name!r} is not a torch device (e.g. 'cpu', 'cuda', 'cuda:0'): {e}") from e
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"SAM: device {name!r} asked for, but this torch sees no CUDA GPU; use device 'cpu'")
    return device


def _read_state_dict(torch: Any, path: Path) -> Mapping[str, Any]:
    """The checkpoint's state dict, its tensors in CPU memory: ``load_state_dict``
    copies them into the model's (CPU) parameters before the model moves to its device,
    so mapping them onto a GPU first would only hold the weights there twice (and fail
    on a CPU-only machine for a checkpoint saved from a GPU). ``weights_only``: a
    checkpoint is data; one that needs arbitrary code unpickled is refused."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ConfigError(
            f"SAM checkpoint {str(path)!r} cannot be read as PyTorch weights ({_load_failure(e)}): the file is "
            "corrupt or truncated, or is not a state dict saved with torch.save; get the file again and check its "
            "size against the published one"
        ) from e
    if not isinstance(state, Mapping) or not state or not all(torch.is_tensor(v) for v in state.values()):
        kind = type(state).__name__
        raise ConfigError(
            f"SAM checkpoint {str(path)!r} holds a {kind}, not a state dict (a mapping of parameter "
            "names to tensors): save the model's state_dict() itself"
        )
    return state


def _build_model(segment_anything: Any, config: SamConfig) -> Any:
    """The model of ``config.model_type`` with untrained weights."""
    if config.model_type != CUSTOM_MODEL_TYPE:
        # checkpoint=None: the weights are loaded by _read_state_dict, with cvfd's checks
        # and messages and onto the configured device.
        return segment_anything.sam_model_registry[config.model_type](checkpoint=None)
    assert config.architecture is not None, "SamConfig requires an architecture with model_type 'custom'"
    return _build_custom(config.architecture)


def _build_custom(arch: SamArchitecture) -> Any:
    """A SAM of ``arch``, wired as segment-anything's ``_build_sam`` wires the
    standard ones (same layer norms, relative positions, windowing)."""
    from functools import partial

    import torch
    from segment_anything.modeling import ImageEncoderViT, MaskDecoder, PromptEncoder, Sam, TwoWayTransformer

    side = arch.image_embedding_size
    return Sam(
        image_encoder=ImageEncoderViT(
            depth=arch.encoder_depth,
            embed_dim=arch.encoder_embed_dim,
            img_size=arch.image_size,
            mlp_ratio=arch.encoder_mlp_ratio,
            norm_layer=partial(torch.nn.LayerNorm, eps=1e-6),
            num_heads=arch.encoder_num_heads,
            patch_size=arch.patch_size,
            qkv_bias=True,
            use_rel_pos=True,
            global_attn_indexes=tuple(arch.encoder_global_attn_indexes),
            window_size=arch.encoder_window_size,
            out_chans=arch.prompt_embed_dim,
        ),
        prompt_encoder=PromptEncoder(
            embed_dim=arch.prompt_embed_dim,
            image_embedding_size=(side, side),
            input_image_size=(arch.image_size, arch.image_size),
            mask_in_chans=arch.mask_in_chans,
        ),
        mask_decoder=MaskDecoder(
            num_multimask_outputs=arch.num_multimask_outputs,
            transformer=TwoWayTransformer(
                depth=arch.decoder_depth,
                embedding_dim=arch.prompt_embed_dim,
                mlp_dim=arch.decoder_mlp_dim,
                num_heads=arch.decoder_num_heads,
            ),
            transformer_dim=arch.prompt_embed_dim,
            iou_head_depth=arch.iou_head_depth,
            iou_head_hidden_dim=arch.iou_head_hidden_dim,
        ),
        pixel_mean=list(arch.pixel_mean),
        pixel_std=list(arch.pixel_std),
    )


def _check_state_dict(expected: Mapping[str, Any], state: Mapping[str, Any], path: Path, config: SamConfig) -> None:
    """Refuses a checkpoint whose parameter names or shapes are not the model's, saying
    which (torch's own message is one line per tensor: hundreds for a wrong model)."""
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    resized = [
        f"{k} {tuple(state[k].shape)} (model: {tuple(expected[k].shape)})"
        for k in expected
        if k in state and tuple(state[k].shape) != tuple(expected[k].shape)
    ]
    if not (missing or unexpected or resized):
        return
    problems = []
    for label, keys in (("missing", missing), ("unexpected", unexpected), ("of another shape", resized)):
        if keys:
            more = f" and {len(keys) - MAX_KEYS_LISTED} more" if len(keys) > MAX_KEYS_LISTED else ""
            problems.append(f"{len(keys)} {label}: {', '.join(keys[:MAX_KEYS_LISTED])}{more}")
    if config.model_type == CUSTOM_MODEL_TYPE:
        fix = "set the architecture fields to those the checkpoint was trained with"
    else:
        fix = (
            "name the model type the checkpoint was made for ("
            + ", ".join(f"{t}: {f}" for t, f in STANDARD_MODEL_TYPES.items())
            + ")"
        )
    raise ConfigError(
        f"SAM checkpoint {str(path)!r} is not a {config.model_type} model's state dict: {'; '.join(problems)}; {fix}"
    )


def _load_failure(e: Exception) -> str:
    """What ``torch.load`` found wrong, in one line. Its weights-only refusal is a
    paragraph that advises ``weights_only=False``: wrong here (that would unpickle
    arbitrary code, and a corrupt file gives the same refusal), so only its detail is kept."""
    text = str(e).strip()
    if WEIGHTS_ONLY_REFUSAL in text:
        after = text.split(WEIGHTS_ONLY_DETAIL, 1)[-1].strip().splitlines() if WEIGHTS_ONLY_DETAIL in text else []
        detail = after[0].strip() if after else "no detail"
        return f"torch's weights-only loader refused it: {detail}"
    if not text:
        return f"{type(e).__name__}: the file ends early (empty or cut short)"
    return f"{type(e).__name__}: {text.splitlines()[0]}"


# ------------------------------------------------------------------------------ segmenting


@dataclass(frozen=True)
class _Candidate:
    """One of SAM's masks, reduced to the piece under the prompt: ``mask`` (H, W) bool,
    ``score`` SAM's predicted IoU, ``why`` the reason it is implausible (None: plausible)."""

    index: int
    mask: np.ndarray
    score: float
    why: str | None


class SamSegmenter:
    """Segments the slot's opening with SAM (see the module's description). Implements
    :class:`cvfd.perception.types.Segmenter`. Build it with :func:`load_sam`; the
    constructor takes any object with ``SamPredictor``'s ``set_image`` and ``predict``.

    One instance holds one model and the embedding of the last image; calls are
    serialised with a lock (the predictor's state is per image), so it may be shared
    between threads, one image at a time."""

    def __init__(self, predictor: Predictor, config: SamConfig) -> None:
        self.predictor = predictor
        self.config = config
        self._image_key: bytes | None = None
        self._lock = threading.Lock()

    def segment(self, frame: RgbdFrame, prompt_uv: np.ndarray, expected_radius_px: float) -> SegmentationResult:
        """The opening under ``prompt_uv`` (2,) ``[u, v]`` px, of radius about
        ``expected_radius_px``: ``mask`` (H, W) bool (the piece of SAM's mask that holds
        the prompt pixel, holes filled), ``score`` in [0, 1] (SAM's predicted IoU).

        Raises :class:`~cvfd.errors.PerceptionError` when the prompt is outside the
        image, the expected radius too small, the depth around the prompt missing, or
        none of SAM's masks holds the prompt with a plausible size, roundness and score."""
        color = np.asarray(frame.color)
        depth = np.asarray(frame.depth_m)
        if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
            raise PerceptionError(
                f"SAM segmenter: the colour image must be (H, W, 3) uint8 RGB, got {color.shape} {color.dtype}"
            )
        height, width = color.shape[:2]
        prompt = _checked_prompt(prompt_uv, width, height)
        r = float(expected_radius_px)
        if not (math.isfinite(r) and r >= MIN_EXPECTED_RADIUS_PX):
            raise PerceptionError(
                f"SAM segmenter: the expected opening radius {r:.1f} px is below {MIN_EXPECTED_RADIUS_PX:g} px: the "
                "camera is too far from the slot (or the prior is wrong); take the image from nearer"
            )
        _check_depth_near(depth, (height, width), prompt, DEPTH_CHECK_RADII * r)
        with self._lock:
            self._set_image(color)
            masks, scores, _ = self.predictor.predict(
                point_coords=prompt[None, :], point_labels=np.array([1]), multimask_output=self.config.multimask
            )
        candidates = [
            self._judge(i, m, s, prompt, r, (height, width)) for i, (m, s) in enumerate(zip(masks, np.ravel(scores)))
        ]
        plausible = [c for c in candidates if c.why is None]
        if not plausible:
            reasons = "; ".join(f"mask {c.index + 1}: {c.why}" for c in candidates) or "SAM returned no mask"
            raise PerceptionError(
                f"SAM segmenter: no plausible slot opening under the prompt ({reasons}); retake the image from the "
                "slot's view pose (or check the panel spec if the slot is not where the spec puts it)"
            )
        best = max(plausible, key=lambda c: c.score)
        return SegmentationResult(mask=best.mask, score=float(np.clip(best.score, 0.0, 1.0)))

    def _set_image(self, color: np.ndarray) -> None:
        """The predictor's embedding of ``color``, computed unless it is that of the
        last image. Keyed by the pixels' digest, not the array's identity: a camera
        driver may reuse one buffer for every frame."""
        key = hashlib.blake2b(np.ascontiguousarray(color).data, digest_size=16).digest() + repr(color.shape).encode()
        if key == self._image_key:
            return
        self._image_key = None  # if set_image fails half-way, the old embedding is gone
        self.predictor.set_image(color, "RGB")
        self._image_key = key

    def _judge(
        self, index: int, raw: np.ndarray, score: float, prompt: np.ndarray, r: float, shape: tuple[int, int]
    ) -> _Candidate:
        """One of SAM's masks, reduced to the piece under the prompt and judged
        (``shape``: the image's (H, W))."""
        cfg = self.config
        mask = np.asarray(raw).astype(bool)
        u, v = np.rint(prompt).astype(int)
        score = float(score)

        def refuse(why: str) -> _Candidate:
            return _Candidate(index, mask, score, why)

        if mask.shape != shape:  # SamPredictor scales its masks to the image: a predictor's bug
            return refuse(f"of shape {mask.shape}, not the image's {shape}")
        if not mask[v, u]:
            return refuse("does not contain the prompt pixel")
        piece = _piece_under(mask, u, v)
        ratio = float(piece.sum()) / (math.pi * r * r)
        if not cfg.min_area_ratio <= ratio <= cfg.max_area_ratio:
            return refuse(f"area {ratio:.2f} x the expected (allowed {cfg.min_area_ratio:g}-{cfg.max_area_ratio:g})")
        roundness = roundness_of(piece)
        if roundness is None:
            return refuse("outline too small to fit an ellipse")
        axis_ratio, fill_ratio = roundness
        if axis_ratio < cfg.min_axis_ratio or fill_ratio < cfg.min_fill_ratio:
            return refuse(
                f"not round (axis ratio {axis_ratio:.2f}, fill {fill_ratio:.2f}; need "
                f"{cfg.min_axis_ratio:g} and {cfg.min_fill_ratio:g})"
            )
        if not score >= cfg.min_score:  # also refuses a NaN score
            return refuse(f"predicted IoU {score:.2f} below {cfg.min_score:g}")
        return _Candidate(index, piece, score, None)


def _checked_prompt(prompt_uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """``prompt_uv`` as a float (2,) ``[u, v]``, refused unless it lies in the image."""
    prompt = np.asarray(prompt_uv, dtype=float).reshape(-1)
    if prompt.shape != (2,) or not np.all(np.isfinite(prompt)):
        raise PerceptionError(f"SAM segmenter: the prompt must be a pixel [u, v], got {prompt_uv!r}")
    # Rounded, it must name a pixel: the mask is tested there.
    if not (-0.5 < prompt[0] < width - 0.5 and -0.5 < prompt[1] < height - 0.5):
        raise PerceptionError(
            f"SAM segmenter: the prompt ({prompt[0]:.0f}, {prompt[1]:.0f}) lies outside the {width}x{height} image: "
            "the slot is not in view; move the camera to the slot's view pose and retake the image"
        )
    return prompt


def _check_depth_near(depth: np.ndarray, shape: tuple[int, int], prompt: np.ndarray, radius_px: float) -> None:
    """Refuses a frame whose depth is missing (or of another size than the colour)
    around the prompt: the opening's pose needs the depth of its surroundings."""
    if depth.shape != shape:
        raise PerceptionError(
            f"SAM segmenter: the depth image {depth.shape} is not aligned to the colour "
            f"image {shape}: capture aligned frames"
        )
    h = int(math.ceil(radius_px))
    u, v = np.rint(prompt).astype(int)
    window = depth[max(v - h, 0) : v + h + 1, max(u - h, 0) : u + h + 1]
    if not np.any(window > 0.0):
        raise PerceptionError(
            "SAM segmenter: no depth at all around the slot: check that the depth stream is on and the lens and "
            "projector are clean, then retake the image"
        )


def _piece_under(mask: np.ndarray, u: int, v: int) -> np.ndarray:
    """(H, W) bool: the 8-connected piece of ``mask`` holding pixel ``(u, v)``, holes
    filled (SAM leaves speckles inside a dark bore)."""
    _, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    return fill_holes(labels == labels[v, u])
