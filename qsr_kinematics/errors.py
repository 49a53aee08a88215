"""The one exception type users see for bad input (files, specs, arrays)."""


class QSRKError(ValueError):
    """Bad input at the edge of the library: the message names the field, the expected and the actual value.

    The CLI prints the message on one line and exits with status 2.
    """


def shown(value) -> str:
    """repr() of a value for a message, numpy scalars and arrays as the plain numbers and lists a user wrote
    (`nan`, `[1.0, 0.5]`, not `np.float64(nan)`)."""
    if hasattr(value, "tolist"):
        value = value.tolist()
    elif isinstance(value, (list, tuple)):
        value = [v.tolist() if hasattr(v, "tolist") else v for v in value]
    return repr(value)


def input_file(path, what: str = "file"):
    """path as a Path when it names an existing file; else QSRKError saying which of the two it is not
    (a folder given where a file is read is not 'no such file'). what: the kind of file, for the message."""
    from pathlib import Path

    path = Path(path)
    if path.is_dir():
        raise QSRKError(f"{path}: expected a {what}, got a folder")
    if not path.is_file():
        raise QSRKError(f"{path}: no such {what}" if what.endswith("file") else f"{path}: no such file ({what})")
    return path
