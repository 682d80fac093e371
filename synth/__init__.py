"""The synthetic industrial RGB-D world: procedural objects of the ten categories, table-top videos with
ground truth in the bridge's folder format, and the paper's virtual depth views of CAD models."""

from synth.objects import InstanceSpec, World, build_mesh
from synth.video import generate_dataset, generate_video, iter_video_frames
from synth.views import virtual_depth_views

__all__ = [
    "InstanceSpec",
    "World",
    "build_mesh",
    "generate_dataset",
    "generate_video",
    "iter_video_frames",
    "virtual_depth_views",
]
