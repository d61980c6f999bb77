"""The offline plan through the three onnxruntime graphs equals ``ResWorld.forward``.

Inputs: k + 1 frames per sample with distinct ego poses; ``cam_to_target`` and
``frame_to_current`` come from ``resworld/geometry.py`` (numpy, float64), as the
service computes them (``resworld_runtime/offline.py``).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from export.specs import offline_inputs
from resworld_runtime.offline import frame_geometry, plan_offline
from resworld_runtime.loader import load_model
from resworld.geometry import check_rigid, relative_pose


@pytest.mark.parametrize(
    "mode,deform_op",
    [("warp", "gridsample"), ("project", "gridsample"), ("warp", "custom"), ("warp", "decomposed")],
)
def test_three_graphs_equal_the_offline_model(export_tiny, mode, deform_op):
    exp = export_tiny(mode, deform_op)
    runtime = load_model(exp.model_dir)
    inputs = offline_inputs(exp.cfg, 2, np.random.default_rng(11))
    poses = inputs["ego_to_global"]
    assert poses.dtype == np.float64
    for b in range(2):  # every frame has its own pose
        for f in range(1, exp.cfg.num_frames):
            assert np.linalg.norm(relative_pose(poses[b, 0], poses[b, f])[:3, 3]) > 0.5
    got = plan_offline(runtime.run, exp.manifest.config, **inputs)
    with torch.no_grad():
        ref = exp.model(**{k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in inputs.items()})
    for name in ("prior_trajectory", "final_trajectory"):
        r = getattr(ref, name).numpy()
        assert got[name].shape == r.shape == (2, 3, 6, 2)
        np.testing.assert_allclose(got[name], r, atol=1e-4, rtol=0, err_msg=name)


def test_project_mode_history_goes_into_the_current_frame(export_tiny):
    """project: history cameras are moved into the current ego frame; warp: each frame stays in its own."""
    exp = export_tiny("project")
    inputs = offline_inputs(exp.cfg, 1, np.random.default_rng(5))
    project = frame_geometry(exp.manifest.config, inputs["ego_to_global"][0], inputs["cam_to_ego"][0])
    warp_cfg = {**exp.manifest.config, "flags": {**exp.manifest.config["flags"], "temporal_mode": "warp"}}
    warp = frame_geometry(warp_cfg, inputs["ego_to_global"][0], inputs["cam_to_ego"][0])
    np.testing.assert_allclose(project["cam_to_target"][0], inputs["cam_to_ego"][0, 0], atol=1e-5)
    assert not np.allclose(project["cam_to_target"][1], inputs["cam_to_ego"][0, 1], atol=1e-2)
    np.testing.assert_array_equal(warp["cam_to_target"], inputs["cam_to_ego"][0])
    for t in project["cam_to_target"].reshape(-1, 4, 4):
        assert check_rigid(t) is None
