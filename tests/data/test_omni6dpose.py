import json
import sys

import numpy as np
import pytest

from rfmpose.errors import UserError

H, W = 40, 50


def _write_frame(root):
    from rfmpose.data.omni6dpose import write_exr

    folder = root / "ROPE" / "scene_0001"
    folder.mkdir(parents=True)
    depth = np.full((H, W), 0.8, np.float32)
    depth[0, :] = 2000.0  # invalid (> 1000)
    mask = np.zeros((H, W), np.float32)
    mask[0:20, 0:20] = 3 / 255.0
    mask[25:35, 25:45] = 7 / 255.0
    write_exr(folder / "0000_depth.exr", depth)
    write_exr(folder / "0000_mask.exr", mask)
    meta = {
        "camera": {"intrinsics": {"fx": 100.0, "fy": 110.0, "cx": 25.0, "cy": 20.0,
                                  "width": W, "height": H}},
        "objects": {
            "3_mug": {"meta": {"oid": "real-mug_1", "class_name": "mug", "class_label": 9,
                               "scale": [1, 1, 1], "bbox_side_len": [0.1, 0.09, 0.08]},
                      "quaternion_wxyz": [1, 0, 0, 0], "translation": [0.0, 0.1, 0.8],
                      "is_valid": True},
            "7_shoe": {"meta": {"oid": "real-shoe_2", "class_name": "shoe", "class_label": 40,
                                "scale": [1, 1, 1], "bbox_side_len": [0.3, 0.1, 0.1]},
                       "quaternion_wxyz": [1, 0, 0, 0], "translation": [0, 0, 1], "is_valid": True},
        },
    }
    (folder / "0000_meta.json").write_text(json.dumps(meta))
    obj_meta = {"instance_dict": {"real-mug_1": {"dimensions": [0.1, 0.09, 0.08], "tag": {
        "symmetry": {"any": False, "x": "none", "y": "none", "z": "none"}}}}}
    (root / "Meta").mkdir()
    (root / "Meta" / "obj_meta.json").write_text(json.dumps(obj_meta))
    return folder / "0000"


def test_read_rope_frame(tmp_path, capsys):
    pytest.importorskip("OpenEXR")
    from rfmpose.data.datamodules import Omni6DPoseDataModule

    _write_frame(tmp_path)
    dm = Omni6DPoseDataModule(root=str(tmp_path), num_points=64, num_workers=0)
    dm.setup("test")
    assert len(dm.test_set) == 1  # the shoe is outside the NOCS categories
    s = dm.test_set[0]
    assert s["frame_id"] == "Omni6DPose/ROPE/scene_0001/0000"
    assert s["symmetry"] == "any=False x=none y=none z=none"
    assert int(s["category"]) == 5 and int(s["instance_id"]) == 3
    pts = s["points"].numpy()
    np.testing.assert_allclose(pts[:, 2], 0.8, atol=1e-6)  # the invalid top row is excluded
    assert pts[:, 1].min() >= (1 - 20) * 0.8 / 110.0 - 1e-6
    np.testing.assert_allclose(s["size"].numpy(), [0.1, 0.09, 0.08], atol=1e-6)
    assert "1 objects outside the NOCS categories" in capsys.readouterr().err


def test_missing_exr_package_names_it(tmp_path, monkeypatch):
    from rfmpose.data.omni6dpose import read_exr

    monkeypatch.setitem(sys.modules, "OpenEXR", None)
    with pytest.raises(UserError, match="pip install OpenEXR"):
        read_exr(tmp_path / "x_depth.exr")
