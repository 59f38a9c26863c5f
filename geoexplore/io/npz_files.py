"""Reading geoexplore's own versioned ``.npz`` files (vocabularies, saved maps)."""

from pathlib import Path

import numpy as np

from geoexplore.errors import InputFormatError


def read_versioned_npz(path, fmt: str, version: int, what: str, required=()) -> dict:
    """Arrays of an ``.npz`` written with ``format=fmt`` and ``version=version`` entries.

    Parameters
    ----------
    path : path-like
    fmt, version : str, int
        The expected ``format`` string and ``version`` number.
    what : str
        What the file holds, for messages ("vocabulary", "map").
    required : iterable of str
        Arrays that must be present; only these are returned (read eagerly, no pickle).

    Returns
    -------
    dict of str -> ndarray

    Raises
    ------
    InputFormatError
        Unreadable, another format or version, or a required array missing; one line naming the file.
    """
    path = Path(path)
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputFormatError(f"{path}: cannot read {what} file ({exc})") from exc
    with z:
        if "format" not in z or str(z["format"]) != fmt:
            raise InputFormatError(f"{path}: not a geoexplore {what} (missing format '{fmt}')")
        if int(z["version"]) != version:
            raise InputFormatError(f"{path}: {what} version {int(z['version'])}, this geoexplore reads {version}")
        missing = [k for k in required if k not in z]
        if missing:
            raise InputFormatError(f"{path}: {what} file lacks arrays {missing}")
        return {k: z[k] for k in required}
