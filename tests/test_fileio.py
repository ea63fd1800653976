"""Atomic writes leave the old file intact on failure or SIGKILL and no temporary files behind;
a new file gets the umask's mode, a replaced one keeps its mode, a read-only one is refused."""

import os
import stat

import pytest
import stalled_writes

from rfmpose.errors import UserError
from rfmpose.fileio import atomic_write, torch_save, write_json, write_text


@pytest.fixture(params=["anonymous", "named"])
def temp_kind(request, monkeypatch):
    """Run a test with O_TMPFILE files and with the named temporary file used without it."""
    if request.param == "named":
        monkeypatch.delattr(os, "O_TMPFILE", raising=False)
    return request.param


def _require_anonymous_files(folder):
    try:
        os.close(os.open(folder, os.O_TMPFILE | os.O_WRONLY, 0o600))
    except (AttributeError, OSError):
        pytest.skip("no O_TMPFILE here: a SIGKILL can leave the hidden temporary file")


def test_replaces_on_success(tmp_path):
    target = tmp_path / "out.json"
    write_json(target, {"a": 1})
    write_json(target, {"a": 2})
    assert target.read_text().strip().replace(" ", "").replace("\n", "") == '{"a":2}'
    assert os.listdir(tmp_path) == ["out.json"]


def test_failure_keeps_the_previous_file(tmp_path, temp_kind):
    target = tmp_path / "metrics.json"
    target.write_text("good")
    with pytest.raises(RuntimeError):
        with atomic_write(target) as fh:
            fh.write("half")
            raise RuntimeError("interrupted")
    assert target.read_text() == "good"
    assert os.listdir(tmp_path) == ["metrics.json"]


def test_torch_save_round_trip(tmp_path):
    import torch

    torch_save({"x": torch.arange(3)}, tmp_path / "a.pt")
    assert torch.load(tmp_path / "a.pt", weights_only=True)["x"].tolist() == [0, 1, 2]


def test_json_is_strict_and_converts_arrays(tmp_path):
    import json
    import math

    import numpy as np
    import torch

    write_json(tmp_path / "m.json", {"nan": math.nan, "inf": [1.0, math.inf], "t": torch.tensor([0.5]),
                                     "a": np.float32(2.0), "tuple": (1, 2)})
    assert json.loads((tmp_path / "m.json").read_text()) == {"nan": None, "inf": [1.0, None], "t": [0.5],
                                                            "a": 2.0, "tuple": [1, 2]}


KILLED_WRITES = {
    "write_json": "from rfmpose.fileio import write_json\nwrite_json(TARGET, {'rows': ['x' * 100] * 50_000})",
    "torch_save": "import torch\nfrom rfmpose.fileio import torch_save\ntorch_save({'w': torch.ones(1_000_000)}, TARGET)",
}


@pytest.mark.parametrize("writer", sorted(KILLED_WRITES))
def test_a_write_killed_half_way_leaves_only_the_previous_file(tmp_path, writer):
    # The child's write stalls after 1 MB has reached the disk; SIGKILL runs no cleanup code.
    _require_anonymous_files(tmp_path)
    target = tmp_path / "out" / "result"
    target.parent.mkdir()
    target.write_text("previous\n")
    stalled_writes.kill_when_stalled(f"TARGET = {str(target)!r}\n"
                                     f"stalled_writes.install({str(target.parent)!r})\n{KILLED_WRITES[writer]}")
    assert os.listdir(target.parent) == ["result"]
    assert target.read_text() == "previous\n"


def _mode(path):
    return stat.S_IMODE(os.stat(path).st_mode)


def test_new_files_get_the_umask_mode_and_replaced_files_keep_theirs(tmp_path, temp_kind):
    umask = os.umask(0o027)
    try:
        write_json(tmp_path / "new.json", {"a": 1})
        torch_save({"a": 1}, tmp_path / "new.pt")
    finally:
        os.umask(umask)
    assert _mode(tmp_path / "new.json") == _mode(tmp_path / "new.pt") == 0o666 & ~0o027
    kept = tmp_path / "kept.txt"
    kept.write_text("old")
    os.chmod(kept, 0o604)
    write_text(kept, "new")
    assert kept.read_text() == "new" and _mode(kept) == 0o604


def test_a_read_only_target_or_folder_is_refused_and_left_unchanged(tmp_path):
    target = tmp_path / "out.json"
    target.write_text("keep\n")
    os.chmod(target, 0o444)
    with pytest.raises(UserError, match="out.json is read-only") as exc:
        write_json(target, {"a": 1})
    assert "\n" not in str(exc.value)
    assert target.read_text() == "keep\n" and _mode(target) == 0o444 and os.listdir(tmp_path) == ["out.json"]
    folder = tmp_path / "ro"
    folder.mkdir()
    (folder / "m.json").write_text("keep\n")
    os.chmod(folder, 0o555)
    try:
        for name in ("m.json", "new.json"):
            with pytest.raises(UserError, match=f"{name}: its folder .*ro is read-only"):
                write_json(folder / name, {"a": 1})
    finally:
        os.chmod(folder, 0o755)
    assert os.listdir(folder) == ["m.json"] and (folder / "m.json").read_text() == "keep\n"


def test_non_regular_targets_are_refused_and_left_as_they_are(tmp_path):
    """A symlink (to /dev/null or to a file), a device, a pipe, a folder: never replaced or written through."""
    real = tmp_path / "real.json"
    real.write_text("keep\n")
    for name, make in (("to_null", lambda p: os.symlink("/dev/null", p)), ("to_file", lambda p: os.symlink(real, p)),
                       ("fifo", os.mkfifo), ("folder", os.mkdir)):
        path = tmp_path / name
        make(path)
        with pytest.raises(UserError, match="symbolic link|not a regular file|a folder") as exc:
            write_json(path, {"a": 1})
        assert "\n" not in str(exc.value)
        assert os.path.lexists(path)
    assert os.path.islink(tmp_path / "to_null") and os.readlink(tmp_path / "to_null") == "/dev/null"
    assert real.read_text() == "keep\n"
    with pytest.raises(UserError, match="not a regular file"):
        write_text("/dev/null", "x")


def test_a_streamed_file_is_committed_with_the_other_files_or_discarded(tmp_path, monkeypatch):
    """rfmpose track's transaction: lines stream into a hidden file beside track.jsonl and get its
    name only with summary.json; a discarded stream or a failed commit changes nothing, and the
    error names the target whose write failed."""
    import errno

    from rfmpose.fileio import StreamedFile, write_files

    track, summary = tmp_path / "track.jsonl", tmp_path / "summary.json"
    track.write_text("old lines\n")
    summary.write_text("old summary\n")
    stream = StreamedFile(track)
    stream.write("line 1\n")
    assert open(stream.staging).read() == "line 1\n" and os.path.basename(stream.staging).startswith(".track.jsonl.")
    stream.discard()
    assert sorted(os.listdir(tmp_path)) == ["summary.json", "track.jsonl"] and track.read_text() == "old lines\n"

    stream = StreamedFile(track)
    stream.write("line 1\n")
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (_ for _ in ()).throw(OSError(errno.ENOSPC, "No space left")))
    with pytest.raises(OSError, match="No space left") as failed:
        write_files({summary: "new summary\n"}, streamed=[stream])
    assert failed.value.filename in (str(track), str(summary))
    stream.discard()
    assert sorted(os.listdir(tmp_path)) == ["summary.json", "track.jsonl"] and summary.read_text() == "old summary\n"

    monkeypatch.setattr(os, "fsync", real_fsync)
    stream = StreamedFile(track)
    stream.write("line 1\n")
    write_files({summary: "new summary\n"}, streamed=[stream])
    assert (track.read_text(), summary.read_text()) == ("line 1\n", "new summary\n")
    assert sorted(os.listdir(tmp_path)) == ["summary.json", "track.jsonl"]


def test_write_files_names_the_target_whose_write_failed(tmp_path, monkeypatch):
    import errno

    from rfmpose.fileio import write_files

    real_fsync, calls = os.fsync, []

    def second_fails(fd):
        calls.append(fd)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", second_fails)
    with pytest.raises(OSError) as failed:
        write_files({tmp_path / "a.txt": "a", tmp_path / "b.txt": "b"})
    assert failed.value.filename == str(tmp_path / "b.txt") and failed.value.errno == errno.ENOSPC
    assert os.listdir(tmp_path) == []
