"""The demo's scale knobs. The default is small enough for 15 minutes on a 2-core CPU; deploy/demo/paper.toml
is the paper-sized run (23 training videos, 163K proposals, 524 labels, paper nets on a GPU)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from common.config import load_config


class DemoConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    seed: int = 0
    # --- the synthetic dataset (the paper: 23 training videos, 3 test videos, 540x960 at 5-6 fps) ----
    width: int = 960
    height: int = 540
    train_videos_per_category: int = Field(1, ge=1)
    test_videos: int = Field(4, ge=1, description="mixed videos of unseen instances (more = steadier scores)")
    frames_per_video: int = Field(16, ge=1)
    objects_per_video: int = Field(6, ge=1)
    # --- pretraining (the paper: ModelNet40 views for the Depth-Net, ImageNet for the RGB-Net) --------
    pretrain_meshes_per_category: int = Field(4, ge=1, description="meshes per generic CAD family")
    pretrain_points: int = Field(10000, ge=1000, description="surface points per mesh (the paper: 40,000)")
    pretrain_depth_iterations: int = Field(400, ge=1)
    pretrain_rgb_iterations: int = Field(600, ge=1)
    # --- the human and the GP (the paper: 524 of 163K = 0.3%, about 50 per category, tau = 0.7) -------
    label_fraction: float = Field(0.01, gt=0, le=1)
    min_labels_per_category: int = Field(5, ge=1)
    clean_iou: float = Field(0.5, description="a person labels proposals that are clearly one object")
    tau: float = Field(0.7, gt=0, le=1)
    controlled_capture: bool = Field(
        False, description="train on GP labels restricted to each training video's declared category"
    )
    # --- training (the paper: eta = 1, GPU preset) ------------------------------------------------
    eta: float = Field(1.0, ge=0, le=1)
    preset: str = "cpu"
    arch: Literal["paper", "lite"] = "lite"
    train_iterations_scale: float = Field(1.0, gt=0, description="scales every fine-tuning step's iterations")
    self_training_rounds: int = Field(
        0, ge=0, description="after the first fine-tune: recompute features, propagate, fine-tune again"
    )
    # --- live replay ----------------------------------------------------------------------------
    train_replay_fps: float = Field(8.0, gt=0)
    test_replay_fps: float = Field(10.0, gt=0)
    device: str = "cpu"
    # --- robustness check: kill this service once mid-demo (the launcher must restart it) -----------
    kill_service: str | None = None
    timeout_s: float = Field(1800.0, gt=0, description="give up on any one wait after this long")


def load_demo_config(path: Path | None, overrides: dict) -> DemoConfig:
    return load_config(DemoConfig, "demo", path, overrides)
