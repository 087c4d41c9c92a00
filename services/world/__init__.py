"""The procedural tabletop world (numpy + OpenCV only): objects, scenes, the top-down camera
renderer, visible object/part masks and referring-expression prompts.

The simulator's eye-in-hand camera and the segmenter's synthetic training data both render
through :func:`render_view`, so the camera sees the world the model was trained on.
"""

from services.world.camera import DEFAULT_FOV_DEG, CameraPose, homography, project, unproject
from services.world.catalogue import (
    AFFORDANCES,
    KIND_NAMES,
    KINDS,
    ROBOT_KINDS,
    TOOL_KINDS,
    UMD_AFFORDANCES,
    ObjectKind,
    PartSpec,
    get_kind,
)
from services.world.prompts import (
    AFFORDANCE_TEMPLATES,
    PromptSample,
    Referent,
    affordance_prompt_for,
    affordance_prompts,
    all_templates,
    mask_for,
    object_prompt_for,
    object_prompts,
    prompt_for_target,
    sample_training_prompt,
    test_prompt_samples,
    test_prompts,
)
from services.world.render import (
    RenderEffects,
    View,
    render_sample,
    render_view,
    sample_camera,
)
from services.world.scene import (
    Lighting,
    Scene,
    SceneError,
    SceneObject,
    Table,
    sample_scene,
    scene_from_json,
    scene_to_json,
)
from services.world.shapes import Geometry, get_geometry

__all__ = [
    "AFFORDANCES",
    "AFFORDANCE_TEMPLATES",
    "DEFAULT_FOV_DEG",
    "KINDS",
    "KIND_NAMES",
    "ROBOT_KINDS",
    "TOOL_KINDS",
    "UMD_AFFORDANCES",
    "CameraPose",
    "Geometry",
    "Lighting",
    "ObjectKind",
    "PartSpec",
    "PromptSample",
    "Referent",
    "RenderEffects",
    "Scene",
    "SceneError",
    "SceneObject",
    "Table",
    "View",
    "affordance_prompt_for",
    "affordance_prompts",
    "all_templates",
    "get_geometry",
    "get_kind",
    "homography",
    "mask_for",
    "object_prompt_for",
    "object_prompts",
    "project",
    "prompt_for_target",
    "render_sample",
    "render_view",
    "sample_camera",
    "sample_scene",
    "sample_training_prompt",
    "scene_from_json",
    "scene_to_json",
    "test_prompt_samples",
    "test_prompts",
    "unproject",
]
