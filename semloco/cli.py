"""What every semloco command line shares: one-line input errors and output paths checked up front.

A command validates its whole input (flags, config fields, checkpoints, the paths it will write)
before any work; an input error is one line, ``prog: error: <flag or field>: <what was expected>``,
and exit code 2, never a traceback. Errors raised once the work has started are real failures and
keep their traceback.

Example::

    p = Parser(description=__doc__)
    p.add_argument("--out", type=Path, default=Path("runs/x"))
    a = p.parse_args(argv)
    with input_errors(p):
        out = writable_dir(a.out, "--out")
    ...  # the work
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import zipfile
from contextlib import contextmanager
from pathlib import Path


class Parser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose errors are one line on stderr, exit code 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")


@contextmanager
def input_errors(parser: argparse.ArgumentParser):
    """Turn a ``ValueError`` (and ``OSError`` of a path check) raised inside into ``parser.error``.

    Wrap only the validation that runs before the work: an error from the work itself is a bug or
    a failure to report in full, not an input error.
    """
    try:
        yield
    except (ValueError, OSError) as e:
        parser.error(one_line(e))


def one_line(error: BaseException) -> str:
    """The first line of an exception's message (its type name when it has none)."""
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


def writable_dir(path: str | Path, flag: str) -> Path:
    """Create ``path`` (a folder) if needed and prove it writable with a probe file.

    Raises ``ValueError`` naming ``flag`` when ``path`` is a file, lies under a file, or cannot be
    created or written.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{flag}: {str(path)!r} exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".semloco-write-probe-", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ValueError(f"{flag}: cannot write into {str(path)!r} ({e.strerror or e})") from None
    return path


def writable_file(path: str | Path, flag: str, suffixes: tuple[str, ...] = ()) -> Path:
    """Check that the file ``path`` can be written: not a folder, one of ``suffixes`` (when given),
    its folder created and writable."""
    path = Path(path)
    if suffixes and path.suffix.lower() not in suffixes:
        raise ValueError(f"{flag}: {str(path)!r} must end in {' or '.join(suffixes)}")
    if path.is_dir():
        raise ValueError(f"{flag}: {str(path)!r} is a folder, expected a file name")
    writable_dir(path.parent if str(path.parent) else Path("."), flag)
    return path


def readable_file(path: str | Path, flag: str) -> Path:
    """``path`` as a ``Path`` if it is an existing file, else ``ValueError`` naming ``flag``."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{flag}: {str(path)!r} does not exist")
    if not path.is_file():
        raise ValueError(f"{flag}: {str(path)!r} is not a file")
    return path


def read_log(path: str | Path, flag: str = "--log"):
    """:func:`semloco.trajlog.load_trajectory` with a one-line error naming ``flag``."""
    from semloco.trajlog import load_trajectory

    path = readable_file(path, flag)
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{flag}: {str(path)!r} is not a semloco trajectory log (not an .npz file)")
    try:
        return load_trajectory(path)
    except Exception as e:  # numpy raises ValueError, OSError, BadZipFile, UnpicklingError here
        raise ValueError(f"{flag}: {str(path)!r} is not a semloco trajectory log ({one_line(e)[:120]})") from None


def check_densities(flag: str, values) -> list[float]:
    """Obstacle densities: finite, >= 0, at least one."""
    if not values:
        raise ValueError(f"{flag}: give at least one density")
    return [check_float(flag, v, minimum=0) for v in values]


def check_int(flag: str, value, minimum: int | None = None, maximum: int | None = None) -> int:
    """``value`` if it is an int in ``[minimum, maximum]``, else ``ValueError`` naming ``flag``."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{flag}: expected an integer, got {value!r}")
    _check_range(flag, value, minimum, maximum)
    return value


def check_float(flag: str, value, minimum: float | None = None, maximum: float | None = None,
                positive: bool = False) -> float:
    """``value`` if it is a finite number in ``[minimum, maximum]`` (``> 0`` with ``positive``)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{flag}: expected a finite number, got {value!r}")
    if positive and not value > 0:
        raise ValueError(f"{flag}: must be > 0, got {value}")
    _check_range(flag, value, minimum, maximum)
    return float(value)


def _check_range(flag, value, minimum, maximum):
    if minimum is not None and maximum is not None and not minimum <= value <= maximum:
        raise ValueError(f"{flag}: must lie in [{minimum}, {maximum}], got {value}")
    if minimum is not None and value < minimum:
        raise ValueError(f"{flag}: must be >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{flag}: must be <= {maximum}, got {value}")
