"""The synthetic industrial RGB-D world: procedural objects of the ten categories, table-top videos with
ground truth in the bridge's folder format, and the paper's virtual depth views of CAD models."""

from common.synth.objects import InstanceSpec, World, build_mesh
from common.synth.video import generate_dataset, generate_video, iter_video_frames
from common.synth.views import virtual_depth_views

__all__ = [
    "InstanceSpec",
    "World",
    "build_mesh",
    "generate_dataset",
    "generate_video",
    "iter_video_frames",
    "virtual_depth_views",
]
