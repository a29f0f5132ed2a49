"""Which segmenter perception uses: the ``[perception]`` section of the configuration."""

from __future__ import annotations

from dataclasses import dataclass

from cvfd.errors import ConfigError
from cvfd.perception.classical import ClassicalSegmenter
from cvfd.perception.types import Segmenter

SEGMENTERS = ("classical", "sam")


@dataclass(frozen=True)
class PerceptionConfig:
    """Attributes
    ----------
    segmenter : {"classical", "sam"}
        ``classical`` needs no model; ``sam`` needs the ``sam`` extra and a checkpoint.
    sam_checkpoint : str
        Path of a Segment Anything checkpoint file (never downloaded).
    sam_model_type : str
        ``vit_h``, ``vit_l`` or ``vit_b``: the architecture of that checkpoint.
    view_distance_m : float
        Preferred distance of the camera from the slot's mouth (m).
    """

    segmenter: str = "classical"
    sam_checkpoint: str = ""
    sam_model_type: str = "vit_b"
    view_distance_m: float = 0.25

    def __post_init__(self) -> None:
        if self.segmenter not in SEGMENTERS:
            raise ConfigError(f"perception.segmenter = {self.segmenter!r}: choose one of {list(SEGMENTERS)}")
        if self.segmenter == "sam" and not self.sam_checkpoint:
            raise ConfigError(
                "perception.segmenter = 'sam' needs perception.sam_checkpoint: the path of a "
                "Segment Anything checkpoint file on this machine (weights are never downloaded)"
            )


def build_segmenter(config: PerceptionConfig = PerceptionConfig()) -> Segmenter:
    """The configured segmenter, loaded (a SAM checkpoint is read here: ConfigError if
    the file or the ``sam`` extra is missing)."""
    if config.segmenter == "sam":
        from cvfd.perception.sam import SamConfig, load_sam

        return load_sam(SamConfig(checkpoint_path=config.sam_checkpoint, model_type=config.sam_model_type))
    return ClassicalSegmenter()
