"""Imported as `sitecustomize` by tests/test_reliability.py: makes writes under DLRECON_FAIL_UNDER fail with
errno DLRECON_FAIL_ERRNO (a read-only folder or a full disk, which a root test user cannot make with chmod).
DLRECON_FAIL_OPS=files fails only file writes (the folder itself may be made), else every change fails."""

import builtins
import errno
import io
import os

_ROOT = os.path.abspath(os.environ["DLRECON_FAIL_UNDER"])
_ERR = getattr(errno, os.environ.get("DLRECON_FAIL_ERRNO", "EROFS"))
_ALL = os.environ.get("DLRECON_FAIL_OPS", "all") != "files"


def _hit(path) -> bool:
    try:
        return os.path.abspath(os.fsdecode(path)).startswith(_ROOT)
    except TypeError:
        return False


def _fail(path):
    raise OSError(_ERR, os.strerror(_ERR), os.fsdecode(path))


_open = builtins.open


def _checked_open(file, mode="r", *args, **kw):
    if isinstance(file, (str, bytes, os.PathLike)) and any(c in mode for c in "wax+") and _hit(file):
        _fail(file)
    return _open(file, mode, *args, **kw)


builtins.open = io.open = _checked_open
_os_open = os.open


def _checked_os_open(path, flags, *args, **kw):
    if flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT) and _hit(path):
        _fail(path)
    return _os_open(path, flags, *args, **kw)


os.open = _checked_os_open
if _ALL:
    def _wrap(f):
        def checked(path, *args, **kw):
            if _hit(path):
                _fail(path)
            return f(path, *args, **kw)
        return checked
    for _name in ("mkdir", "rename", "replace", "unlink", "rmdir"):
        setattr(os, _name, _wrap(getattr(os, _name)))
