"""The SAM segmenter: a tiny SAM of the real architecture with random weights, saved,
loaded through the real loader and run through the real predictor on a rendered slot
view; the mask selection with a predictor whose masks are known; checkpoint errors.

Random weights make no useful masks: with them the tests assert the contract (shape,
dtype, the prompt pixel, a typed error), and the selection logic is tested with known
masks. The protocol tests of ``test_perception.py`` build each segmenter without
arguments, which a SAM (it needs a checkpoint) cannot be: its conformance is here.
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path, PurePosixPath

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the SAM segmenter needs the 'sam' extra: pip install -e .[sam]")
pytest.importorskip("segment_anything", reason="the SAM segmenter needs the 'sam' extra: pip install -e .[sam]")

from cvfd.errors import ConfigError, PerceptionError  # noqa: E402
from cvfd.hal.types import RgbdFrame  # noqa: E402
from cvfd.perception.classical import ClassicalSegmenter  # noqa: E402
from cvfd.perception.sam import (  # noqa: E402
    SamArchitecture,
    SamConfig,
    SamSegmenter,
    _build_custom,
    _piece_under,
    load_sam,
)
from cvfd.perception.types import SegmentationResult, Segmenter  # noqa: E402
from perception_fixtures import Viewer, assert_segmenter_contract, slot_prior, view_pose  # noqa: E402
from sim_backend.panel_world import collar_name  # noqa: E402
from sim_backend.workcell import Workcell  # noqa: E402

#: A SAM of the real family, small enough for a test: 64-wide, 2-block ViT on a 256 px
#: input (the predictor resizes a 640x480 image to 256x192 and pads it), a 32-wide
#: decoder. About 220k parameters, a 0.9 MB state dict.
TINY = SamArchitecture(
    image_size=256,
    patch_size=16,
    encoder_embed_dim=64,
    encoder_depth=2,
    encoder_num_heads=4,
    encoder_global_attn_indexes=(1,),
    encoder_window_size=8,
    prompt_embed_dim=32,
    mask_in_chans=8,
    decoder_depth=2,
    decoder_num_heads=2,
    decoder_mlp_dim=64,
    iou_head_hidden_dim=32,
)
#: The same with another width: its state dict must not load into TINY.
OTHER = SamArchitecture(**{**TINY.__dict__, "encoder_embed_dim": 32})
#: Random weights predict random IoUs and masks: judge nothing but the prompt pixel.
PERMISSIVE = dict(min_area_ratio=1e-9, max_area_ratio=1e9, min_axis_ratio=1e-9, min_fill_ratio=1e-9, min_score=0.0)

SLOT = (3, 2)
VIEW = dict(distance_m=0.25, offset_m=(0.003, -0.002), tilt_rad=(math.radians(2.0), math.radians(-1.5)), roll_rad=0.7)


def _save(arch: SamArchitecture, path: Path, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    torch.save(_build_custom(arch).state_dict(), path)
    return path


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> Path:
    return _save(TINY, tmp_path_factory.mktemp("sam") / "tiny_sam.pth")


@pytest.fixture(scope="module")
def tiny_sam(tiny_checkpoint) -> SamSegmenter:
    return load_sam(SamConfig(str(tiny_checkpoint), "custom", TINY, **PERMISSIVE))


@pytest.fixture(scope="module")
def scene():
    """(frame, true centre [u, v], expected radius px, T_base_cam, viewer) of a slot view."""
    cell = Workcell.build(seed=7)
    viewer = Viewer(cell, noise=True, seed=11)
    T_cam = view_pose(slot_prior(cell, SLOT).T_base_slot, **VIEW)
    frame = viewer.capture(T_cam)
    in_cam = (T_cam.inverse() * cell.slot_pose(SLOT)).translation
    uv = viewer.camera.intrinsics.project(in_cam[None])[0]
    radius_px = 605.0 * 0.0175 / in_cam[2]  # tube 3: a 35 mm slot
    return frame, uv, radius_px, T_cam, viewer


class KnownMasks:
    """A predictor that returns given masks and scores, recording its calls."""

    def __init__(self, masks: list[np.ndarray], scores: list[float]) -> None:
        self.masks, self.scores = np.array(masks), np.array(scores, dtype=np.float32)
        self.images: list[np.ndarray] = []
        self.prompts: list[tuple[np.ndarray, np.ndarray, bool]] = []

    def set_image(self, image, image_format="RGB"):
        self.images.append(image)

    def predict(
        self,
        point_coords=None,
        point_labels=None,
        box=None,
        mask_input=None,
        multimask_output=True,
        return_logits=False,
    ):
        self.prompts.append((np.asarray(point_coords), np.asarray(point_labels), multimask_output))
        return self.masks.copy(), self.scores.copy(), np.zeros((len(self.masks), 64, 64), np.float32)


def _disk(centre_uv, radius_px, shape=(480, 640)) -> np.ndarray:
    vv, uu = np.mgrid[: shape[0], : shape[1]]
    return (uu - centre_uv[0]) ** 2 + (vv - centre_uv[1]) ** 2 <= radius_px**2


def _frame(shape=(480, 640), seed=0) -> RgbdFrame:
    rng = np.random.default_rng(seed)
    color = rng.integers(0, 256, (*shape, 3), dtype=np.uint8)
    return RgbdFrame(0.0, color, np.full(shape, 0.25, np.float32), None)


def _known(masks, scores, **config) -> tuple[SamSegmenter, KnownMasks]:
    predictor = KnownMasks(masks, scores)
    return SamSegmenter(predictor, SamConfig("unused.pth", **config)), predictor


# ------------------------------------------------------------------------------ import


def test_the_module_imports_without_torch():
    """Importing cvfd.perception.sam (and the rest of perception) loads no torch."""
    code = (
        "import sys, cvfd.perception.sam, cvfd.perception.slot_fit; "
        "assert 'torch' not in sys.modules and 'segment_anything' not in sys.modules, 'imported'"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


def test_missing_extra_is_a_config_error_saying_what_to_install(monkeypatch, tiny_checkpoint):
    monkeypatch.setitem(sys.modules, "torch", None)  # an import of it now fails
    with pytest.raises(ConfigError, match=r"pip install -e \.\[sam\]"):
        load_sam(SamConfig(str(tiny_checkpoint), "custom", TINY))
    monkeypatch.setitem(sys.modules, "torch", torch)
    monkeypatch.setitem(sys.modules, "segment_anything", None)
    with pytest.raises(ConfigError, match="segment-anything"):
        load_sam(SamConfig(str(tiny_checkpoint), "custom", TINY))


# ------------------------------------------------------------------------------ the tiny model, real path


def test_tiny_model_loads_and_runs_the_real_predictor(tiny_checkpoint, scene):
    frame, uv, radius_px, _, _ = scene
    n_params = sum(p.numel() for p in _build_custom(TINY).parameters())
    start = time.perf_counter()
    segmenter = load_sam(SamConfig(str(tiny_checkpoint), "custom", TINY, **PERMISSIVE))
    loaded = time.perf_counter()
    assert isinstance(segmenter, SamSegmenter)
    model = segmenter.predictor.model
    assert not model.training and model.image_encoder.img_size == TINY.image_size
    # The weights are the saved ones, not a fresh random init.
    saved = torch.load(tiny_checkpoint, weights_only=True)
    assert all(torch.equal(saved[k], v) for k, v in model.state_dict().items())

    segmenter.predictor.set_image(frame.color)
    embedded = time.perf_counter()
    masks, scores, low_res = segmenter.predictor.predict(
        point_coords=uv[None], point_labels=np.array([1]), multimask_output=True
    )
    predicted = time.perf_counter()
    print(
        f"\ntiny SAM: {n_params} parameters, {tiny_checkpoint.stat().st_size / 1e6:.2f} MB; load "
        f"{loaded - start:.3f} s, set_image {embedded - loaded:.3f} s, predict {(predicted - embedded) * 1e3:.1f} ms"
    )
    assert masks.shape == (3, 480, 640) and masks.dtype == bool and scores.shape == (3,)
    assert low_res.shape == (3, 4 * TINY.image_embedding_size, 4 * TINY.image_embedding_size)

    # segment() on the same image: the best-scored raw mask holding the prompt, its piece
    # under the prompt (PERMISSIVE judges nothing else), or a PerceptionError if none does.
    u, v = np.rint(uv).astype(int)
    holding = [i for i in range(3) if masks[i, v, u]]
    try:
        result = segmenter.segment(frame, uv, radius_px)
    except PerceptionError as e:
        assert not holding, e
        assert "does not contain the prompt" in str(e)
        return
    assert isinstance(result, SegmentationResult)
    assert result.mask.shape == frame.depth_m.shape and result.mask.dtype == bool
    assert result.mask[v, u] and 0.0 <= result.score <= 1.0
    best = max(holding, key=lambda i: scores[i])
    assert np.array_equal(result.mask, _piece_under(masks[best], u, v))
    assert np.isclose(result.score, np.clip(scores[best], 0.0, 1.0))


def test_tiny_model_with_default_limits_returns_a_plausible_mask_or_refuses(tiny_checkpoint, scene):
    """The contract with the default plausibility limits: a mask of the image's shape
    containing the prompt, or a PerceptionError saying why (random weights: refusal)."""
    frame, uv, radius_px, _, _ = scene
    segmenter: Segmenter = load_sam(SamConfig(str(tiny_checkpoint), "custom", TINY))
    try:
        result = segmenter.segment(frame, uv, radius_px)
    except PerceptionError as e:
        assert "mask 1:" in str(e)  # each of SAM's masks is accounted for
        return
    u, v = np.rint(uv).astype(int)
    assert result.mask.shape == (480, 640) and result.mask.dtype == bool and result.mask[v, u]
    assert 0.35 <= result.mask.sum() / (math.pi * radius_px**2) <= 1.8


def test_bad_prompts_and_blind_frames_are_perception_errors(tiny_sam, scene):
    frame, uv, radius_px, _, _ = scene
    for outside in ([-5.0, 100.0], [100.0, 480.0], [640.0, 10.0], [np.nan, 3.0], [1.0, 2.0, 3.0]):
        with pytest.raises(PerceptionError, match="outside|must be a pixel"):
            tiny_sam.segment(frame, np.array(outside), radius_px)
    blind = RgbdFrame(frame.t_s, frame.color, np.zeros_like(frame.depth_m), frame.intrinsics)
    with pytest.raises(PerceptionError, match="no depth"):
        tiny_sam.segment(blind, uv, radius_px)
    with pytest.raises(PerceptionError, match="too far"):
        tiny_sam.segment(frame, uv, 2.0)
    grey = RgbdFrame(frame.t_s, frame.color[..., 0], frame.depth_m, frame.intrinsics)
    with pytest.raises(PerceptionError, match="uint8 RGB"):
        tiny_sam.segment(grey, uv, radius_px)


def test_the_embedding_is_computed_once_per_image(tiny_checkpoint, scene):
    frame, uv, radius_px, _, _ = scene
    segmenter = load_sam(SamConfig(str(tiny_checkpoint), "custom", TINY, **PERMISSIVE))
    calls = []
    real = segmenter.predictor.set_image
    segmenter.predictor.set_image = lambda image, fmt="RGB": (calls.append(image.shape), real(image, fmt))
    for prompt in (uv, uv + [3.0, -2.0], uv):
        try:
            segmenter.segment(frame, prompt, radius_px)
        except PerceptionError:
            pass
    assert len(calls) == 1
    changed = frame.color.copy()
    changed[0, 0] ^= 1  # one pixel differs: another image
    try:
        segmenter.segment(RgbdFrame(frame.t_s, changed, frame.depth_m, frame.intrinsics), uv, radius_px)
    except PerceptionError:
        pass
    assert len(calls) == 2


# ------------------------------------------------------------------------------ selection, known masks


def test_the_plausible_mask_under_the_prompt_is_chosen():
    prompt, r = np.array([320.0, 240.0]), 30.0
    elsewhere = _disk([100, 100], r)  # the best score, but not under the prompt
    too_big = _disk(prompt, 3 * r)  # the collar and more
    good = _disk(prompt + [2, -1], r)
    segmenter, predictor = _known([elsewhere, too_big, good], [0.99, 0.95, 0.7])
    result = segmenter.segment(_frame(), prompt, r)
    assert np.array_equal(result.mask, good) and np.isclose(result.score, 0.7)
    coords, labels, multimask = predictor.prompts[0]
    assert np.array_equal(coords, [[320.0, 240.0]]) and np.array_equal(labels, [1]) and multimask
    assert predictor.images[0].shape == (480, 640, 3) and predictor.images[0].dtype == np.uint8


def test_of_two_plausible_masks_the_better_scored_wins():
    prompt, r = np.array([320.0, 240.0]), 30.0
    small = _disk(prompt, 0.8 * r)
    right = _disk(prompt, r)
    segmenter, _ = _known([small, right], [0.6, 0.9])
    assert np.array_equal(segmenter.segment(_frame(), prompt, r).mask, right)
    segmenter, _ = _known([small, right], [0.95, 0.9])
    assert np.array_equal(segmenter.segment(_frame(), prompt, r).mask, small)


def test_the_mask_is_the_piece_under_the_prompt_holes_filled():
    prompt, r = np.array([320.0, 240.0]), 30.0
    opening = _disk(prompt, r)
    speckled = opening & ~_disk(prompt + [5, 5], 3)  # a hole (a glint in the bore)
    stray = _disk([550, 400], 25)  # a blob elsewhere in the same mask
    segmenter, _ = _known([speckled | stray], [0.9], multimask=False)
    result = segmenter.segment(_frame(), prompt, r)
    assert np.array_equal(result.mask, opening)


@pytest.mark.parametrize(
    "case", ["none under the prompt", "too big", "too small", "not round", "low score", "none", "wrong shape"]
)
def test_no_plausible_mask_is_a_perception_error_saying_why(case):
    prompt, r = np.array([320.0, 240.0]), 30.0
    masks, scores, why = {
        "none under the prompt": ([_disk([100, 100], r), _disk([500, 100], r)], [0.9, 0.9], "does not contain"),
        "too big": ([_disk(prompt, 2 * r)], [0.9], r"area [34]\.\d\d x"),
        "too small": ([_disk(prompt, 0.4 * r)], [0.9], "area 0.1"),
        "not round": ([np.abs(np.mgrid[:480, :640][0] - 240) <= 8], [0.9], "area|not round"),
        "low score": ([_disk(prompt, r)], [0.2], "predicted IoU 0.20"),
        "none": (np.zeros((0, 480, 640), bool), [], "no mask"),
        "wrong shape": ([np.ones((240, 320), bool)], [0.9], "not the image's"),
    }[case]
    segmenter, _ = _known(list(masks), scores)
    with pytest.raises(PerceptionError, match=why):
        segmenter.segment(_frame(), prompt, r)


def test_a_thin_bar_of_the_right_area_is_refused_as_not_round():
    prompt, r = np.array([320.0, 240.0]), 30.0
    vv, uu = np.mgrid[:480, :640]
    bar = (np.abs(vv - 240) <= 5) & (np.abs(uu - 320) <= 140)  # 11 x 281 px: about pi r^2
    segmenter, _ = _known([bar], [0.9])
    with pytest.raises(PerceptionError, match="not round"):
        segmenter.segment(_frame(), prompt, r)


def test_protocol_on_a_rendered_view_with_a_sam_that_finds_the_opening(scene):
    """The protocol test of test_perception.py, SAM's masks being the opening (as the
    classical segmenter finds it), the whole collar with its bore, and the tube."""
    frame, uv, radius_px, T_cam, viewer = scene
    _, names = viewer.camera.render_truth(T_cam)
    opening = ClassicalSegmenter().segment(frame, uv, radius_px).mask
    collar = (names == collar_name(SLOT)) | opening
    segmenter, _ = _known([opening, collar, names == "tube3"], [0.88, 0.93, 0.97])
    assert_segmenter_contract(segmenter, frame, uv, radius_px)


# ------------------------------------------------------------------------------ checkpoints


def test_a_missing_checkpoint_names_the_path_and_says_nothing_is_downloaded(tmp_path):
    path = tmp_path / "nowhere" / "sam_vit_b.pth"
    with pytest.raises(ConfigError, match="never downloads") as info:
        load_sam(SamConfig(str(path), "vit_b"))
    assert str(path) in str(info.value) and "sam_vit_b_01ec64.pth" in str(info.value)
    with pytest.raises(ConfigError, match="not a file"):
        load_sam(SamConfig(str(tmp_path), "custom", TINY))  # a folder


def test_a_corrupt_or_truncated_checkpoint_is_a_config_error(tmp_path, tiny_checkpoint):
    noise = tmp_path / "noise.pth"
    noise.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(ConfigError, match="cannot be read") as info:
        load_sam(SamConfig(str(noise), "custom", TINY))
    assert str(noise) in str(info.value) and "set to `False`" not in str(info.value)  # not torch's advice
    cut = tmp_path / "cut.pth"
    cut.write_bytes(tiny_checkpoint.read_bytes()[:100_000])
    with pytest.raises(ConfigError, match="corrupt or truncated"):
        load_sam(SamConfig(str(cut), "custom", TINY))
    empty = tmp_path / "empty.pth"
    empty.write_bytes(b"")
    with pytest.raises(ConfigError, match="cannot be read"):
        load_sam(SamConfig(str(empty), "custom", TINY))


def test_a_checkpoint_that_needs_code_unpickled_is_refused(tmp_path):
    """Weights only: a pickle holding other objects than tensors is not loaded (it
    could run code), whatever it holds."""
    path = tmp_path / "objects.pth"
    torch.save({"w": torch.zeros(3), "where": PurePosixPath("/somewhere")}, path)
    with pytest.raises(ConfigError, match="weights-only loader refused it"):
        load_sam(SamConfig(str(path), "custom", TINY))


def test_a_checkpoint_of_something_else_than_a_state_dict_is_a_config_error(tmp_path):
    path = tmp_path / "tensor.pth"
    torch.save(torch.zeros(3), path)
    with pytest.raises(ConfigError, match="not a state dict"):
        load_sam(SamConfig(str(path), "custom", TINY))
    path = tmp_path / "wrapped.pth"
    torch.save({"model": {"w": torch.zeros(3)}, "epoch": 3}, path)
    with pytest.raises(ConfigError, match="not a state dict"):
        load_sam(SamConfig(str(path), "custom", TINY))


def test_a_checkpoint_of_another_architecture_is_a_config_error(tmp_path, tiny_checkpoint):
    other = _save(OTHER, tmp_path / "other.pth")
    with pytest.raises(ConfigError, match="of another shape") as info:
        load_sam(SamConfig(str(other), "custom", TINY))
    message = str(info.value)
    assert str(other) in message and "architecture fields" in message
    assert len(message) < 1000  # a summary, not one line per tensor
    deeper = _save(SamArchitecture(**{**TINY.__dict__, "encoder_depth": 3}), tmp_path / "deeper.pth")
    with pytest.raises(ConfigError, match="unexpected: image_encoder.blocks.2"):
        load_sam(SamConfig(str(deeper), "custom", TINY))
    # The tiny weights named as a standard model: the registry's vit_b is built, and refused.
    with pytest.raises(ConfigError, match="not a vit_b model's state dict") as info:
        load_sam(SamConfig(str(tiny_checkpoint), "vit_b"))
    assert "vit_h: sam_vit_h_4b8939.pth" in str(info.value)


def test_devices_are_checked(tiny_checkpoint):
    with pytest.raises(ConfigError, match="not a torch device"):
        load_sam(SamConfig(str(tiny_checkpoint), "custom", TINY, device="gpu please"))
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="no CUDA"):
            load_sam(SamConfig(str(tiny_checkpoint), "custom", TINY, device="cuda"))


# ------------------------------------------------------------------------------ config


def test_configs_check_their_values():
    with pytest.raises(ConfigError, match="model_type must be one of"):
        SamConfig("x.pth", "vit_xl")
    with pytest.raises(ConfigError, match="needs an architecture"):
        SamConfig("x.pth", "custom")
    with pytest.raises(ConfigError, match="registry fixes"):
        SamConfig("x.pth", "vit_b", TINY)
    with pytest.raises(ConfigError, match="checkpoint_path is empty"):
        SamConfig(" ")
    with pytest.raises(ConfigError):
        SamConfig("x.pth", min_area_ratio=2.0, max_area_ratio=1.0)
    with pytest.raises(ConfigError):
        SamConfig("x.pth", min_score=1.5)
    with pytest.raises(ConfigError):
        SamConfig("x.pth", min_fill_ratio=0.0)
    with pytest.raises(ConfigError, match="multiple of patch_size"):
        SamArchitecture(image_size=250)
    with pytest.raises(ConfigError, match="encoder_num_heads"):
        SamArchitecture(encoder_embed_dim=64, encoder_num_heads=5)
    with pytest.raises(ConfigError, match="decoder_num_heads"):
        SamArchitecture(prompt_embed_dim=32, decoder_num_heads=3)
    with pytest.raises(ConfigError, match="not blocks"):
        SamArchitecture(encoder_depth=2, encoder_global_attn_indexes=(2, 5))
    assert SamConfig("x.pth").model_type == "vit_b" and SamArchitecture().encoder_embed_dim == 768
