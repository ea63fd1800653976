"""Any run folder the viewer shows: :func:`load_run` tells an ``eval`` folder, a ``track`` folder
and a ``predict --candidates`` output apart and reads it (:mod:`rfmpose.viewer.loading`,
:mod:`rfmpose.viewer.tracks`)."""

from __future__ import annotations

from pathlib import Path

from rfmpose.errors import UserError
from rfmpose.viewer.loading import EVAL_FILE, TRACK_FILE, RunView, load_eval, load_predict
from rfmpose.viewer.tracks import load_track


def load_run(path: str | Path) -> RunView:
    """Read a run folder of ``rfmpose eval`` or ``rfmpose track``, or the JSON of ``rfmpose
    predict --candidates``.

    Raises:
        UserError: Missing, not such a run, a run without candidates (saying how to get them),
            or files that do not parse.
    """
    path = Path(str(path)).expanduser()
    if not path.exists():
        raise UserError(f"{path} does not exist; expected a run folder of rfmpose eval or track, or the .json "
                        "of rfmpose predict --candidates")
    if path.is_file():
        if path.suffix.lower() != ".json":
            raise UserError(f"{path} is a {path.suffix or 'suffix-less'} file; expected a run folder of rfmpose "
                            "eval or track, or the .json of rfmpose predict --candidates")
        return load_predict(path)
    if (path / TRACK_FILE).is_file():
        return load_track(path)
    if (path / EVAL_FILE).is_file():
        return load_eval(path)
    raise UserError(f"{path} is not a run folder of rfmpose eval or track (no {EVAL_FILE} or {TRACK_FILE} in "
                    "it); pass the folder an `rfmpose eval` or `rfmpose track` run wrote, or predict's .json")
