"""Dataset pickles (labels, SPD's mug meta, detections) are read as plain data: a payload never runs."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest

from rfmpose.data.detections import read_detections
from rfmpose.data.readers import load_mug_meta, read_data_pickle, read_label
from rfmpose.errors import UserError


class _Payload:
    """Unpickling it would create a file (the way a malicious pickle runs code)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _label(**extra):
    n = 2
    return {"instance_ids": [1, 2], "class_ids": np.array([1, 6]), "model_list": ["a", "b"],
            "size": np.ones((n, 3)), "scales": np.array([0.1, 0.2]), "rotations": np.stack([np.eye(3)] * n),
            "translations": np.zeros((n, 3)), "handle_visibility": np.array([1, 0]), "bboxes": np.zeros((n, 4)),
            **extra}


@pytest.mark.parametrize("reader", [
    lambda p: read_label(p), lambda p: load_mug_meta(p), lambda p: read_detections(p, (4, 4)),
    lambda p: read_data_pickle(p, "label file"),
])
def test_a_pickle_payload_is_refused_and_never_runs(reader, tmp_path):
    marker = tmp_path / "ran"
    path = tmp_path / "0000_label.pkl"
    path.write_bytes(pickle.dumps(_label(model_list=[_Payload(marker), "b"])))
    with pytest.raises(UserError, match=r"posix.system|os.system|nt.system") as info:
        reader(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)
    assert not marker.exists()


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_labels_of_numpy_arrays_scalars_and_sets_are_read(protocol, tmp_path):
    path = tmp_path / "0000_label.pkl"
    path.write_bytes(pickle.dumps(_label(extra_set={1, 2}, scalar=np.float32(1.5), blob=b"\x00\x01"), protocol=protocol))
    label = read_label(path)
    assert label["class_ids"].tolist() == [1, 6] and label["rotations"].shape == (2, 3, 3)
    assert label["extra_set"] == {1, 2} and label["blob"] == b"\x00\x01"


def test_a_synthetic_worlds_json_label_reads_as_the_pickle_does_and_a_bad_one_is_a_one_line_error(tmp_path):
    from rfmpose.data.readers import label_file, label_json, read_frame_label

    label = _label()
    (tmp_path / "0000_label.pkl").write_bytes(pickle.dumps(label))
    (tmp_path / "0000_label.json").write_text(label_json(label))
    assert label_file(tmp_path / "0000") == tmp_path / "0000_label.json"  # the JSON first
    from_json, from_pickle = read_frame_label(tmp_path / "0000"), read_label(tmp_path / "0000_label.pkl")
    for key in ("class_ids", "instance_ids", "size", "scales", "rotations", "translations"):
        np.testing.assert_array_equal(from_json[key], from_pickle[key])
    assert from_json["model_list"] == ["a", "b"]
    bad = tmp_path / "0001_label.json"
    bad.write_text(label_json(_label(rotations=np.zeros((2, 3)))))
    with pytest.raises(UserError, match=r"label file .*0001_label.json: rotations has shape \(2, 3\)"):
        read_label(bad)
    bad.write_text('{"class_ids": [1, ')
    with pytest.raises(UserError, match=r"cannot read label file .*0001_label.json: JSONDecodeError") as info:
        read_label(bad)
    assert "\n" not in str(info.value)
    with pytest.raises(UserError, match=r"missing file .*0002_label.json \(or SPD's 0002_label.pkl\)"):
        read_frame_label(tmp_path / "0002")
