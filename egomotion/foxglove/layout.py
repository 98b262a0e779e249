"""The Foxglove layout that shows a run's channels (docs/foxglove-layout.json): the 3D view of the path, the
ground truth and the camera, beside the left image, the inlier overlay and the colour-mapped depth.

The panels' settings are built with the SDK's own layout types (``foxglove.layouts``), so their field names are
Foxglove's; they are laid out in the file format of Foxglove's "Import from file..." (``configById`` and the
``layout`` split tree). ``python -m egomotion.foxglove.layout [FILE]`` writes it (default: stdout).
"""
from __future__ import annotations

import json
import sys
from typing import Any

from .channels import CAMERA_FRAME, DEPTH_TOPIC, GROUND_TRUTH_TOPIC, INLIERS_TOPIC, LEFT_TOPIC, PATH_TOPIC, \
    POSE_TOPIC, WORLD_FRAME

DEPTH_RANGE_M = (0.0, 50.0)  # the depth panel's turbo colour map spans the dashboard's depth range
THREE_D = "3D!egomotion"
PANELS = {"left": "Image!left", "inliers": "Image!inliers", "depth": "Image!depth"}


def _config(model: Any) -> dict:
    """A ``foxglove.layouts`` config as the JSON object Foxglove stores (unset fields left out)."""
    return json.loads(model.to_json())


def layout() -> dict:
    """The layout as a JSON-ready dict."""
    import foxglove.layouts as fl

    scene = fl.ThreeDeeConfig(
        follow_tf=CAMERA_FRAME, fixed_frame=WORLD_FRAME, follow_mode="follow-position",
        camera_state=fl.ThreeDeeCameraState(distance=60.0, perspective=True, phi=55.0, theta_offset=-90.0),
        topics={
            PATH_TOPIC: fl.BaseRendererPosesTopicSettings(visible=True, type="line", line_width=0.3,
                                                          gradient=("#2563ebff", "#2563ebff")),
            GROUND_TRUTH_TOPIC: fl.BaseRendererPosesTopicSettings(visible=True, type="line", line_width=0.3,
                                                                  gradient=("#16a34aff", "#16a34aff")),
            POSE_TOPIC: fl.BaseRendererPoseTopicSettings(visible=True, type="axis", axis_scale=2.0),
        },
        layers={"grid": fl.BaseRendererGridLayerSettings(instance_id="grid", visible=True, frame_id=WORLD_FRAME,
                                                         size=200.0, divisions=20)},
    )
    images = {
        PANELS["left"]: fl.ImageConfig(image_mode=fl.ImageModeConfig(image_topic=LEFT_TOPIC)),
        PANELS["inliers"]: fl.ImageConfig(image_mode=fl.ImageModeConfig(image_topic=INLIERS_TOPIC)),
        PANELS["depth"]: fl.ImageConfig(image_mode=fl.ImageModeConfig(
            image_topic=DEPTH_TOPIC, color_mode="colormap", color_map="turbo",
            min_value=DEPTH_RANGE_M[0], max_value=DEPTH_RANGE_M[1])),
    }
    return {
        "configById": {THREE_D: _config(scene), **{key: _config(value) for key, value in images.items()}},
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {
            "direction": "row", "splitPercentage": 55, "first": THREE_D,
            "second": {"direction": "column", "splitPercentage": 34, "first": PANELS["left"],
                       "second": {"direction": "column", "splitPercentage": 50, "first": PANELS["inliers"],
                                  "second": PANELS["depth"]}},
        },
    }


def layout_json() -> str:
    """:func:`layout` as the text of docs/foxglove-layout.json."""
    return json.dumps(layout(), indent=2) + "\n"


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args:
        with open(args[0], "w") as handle:
            handle.write(layout_json())
    else:
        sys.stdout.write(layout_json())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
