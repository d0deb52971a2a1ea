"""The bus's files, carried to every Ray node in the runtime environment.

A zenoh config, the router's user list and the TLS certificates are files, named by ``ZENRL_*``
path variables. On a Ray cluster the process that reads them may run on a node that has none of
them: nothing says the nodes share a file system. So ``zenrl up --ray`` reads each named file
once, on the machine it runs on, and puts its contents in the runtime environment
(:func:`pack`); each host writes them into a private directory of its own node before its
service starts, and points the variables there (:func:`unpack`). They travel as the passwords
already do: in Ray's runtime environment, never on a command line or in a log line.
"""

from __future__ import annotations

import base64
import os
import shutil
import stat
import tempfile
from collections.abc import Mapping, MutableMapping
from pathlib import Path

FILE_VARIABLES = (
    "ZENRL_ZENOH_CONFIG",
    "ZENRL_AUTH_DICTIONARY",
    "ZENRL_TLS_ROOT_CA",
    "ZENRL_TLS_CERT",
    "ZENRL_TLS_KEY",
)
PACKED_PREFIX = "ZENRL_PACKED_"
"""``ZENRL_PACKED_ZENRL_TLS_CERT="<suffix>:<base64 of the bytes>"``: the suffix is kept because
zenoh reads a config's format from its file name (``.json5``, ``.yaml``)."""
MAX_FILE_BYTES = 256 * 1024  # configs and certificates are a few KiB; refuse a mistaken path


def pack(environment: Mapping[str, str]) -> dict[str, str]:
    """``environment`` with each file variable's file carried by value instead of by path."""
    packed = dict(environment)
    for name in FILE_VARIABLES:
        path = packed.pop(name, "")
        if not path:
            continue
        file = Path(path)
        try:
            size = file.stat().st_size
        except OSError as exc:
            raise RuntimeError(f"{name}={path}: cannot read it ({exc.strerror})") from None
        if size > MAX_FILE_BYTES:
            raise RuntimeError(f"{name}={path}: {size} bytes, more than {MAX_FILE_BYTES}")
        suffix = "".join(c for c in file.suffix if c.isalnum() or c == ".")
        content = base64.b64encode(file.read_bytes()).decode("ascii")
        packed[PACKED_PREFIX + name] = f"{suffix}:{content}"
    return packed


def _private_directory(host_name: str) -> Path:
    """``<tmp>/zenrl-ray-<uid>/<host_name>``, emptied: only this user may read it. One per host
    name, so a restarted host reuses its place instead of leaving one behind per restart."""
    root = Path(tempfile.gettempdir()) / f"zenrl-ray-{os.getuid()}"
    root.mkdir(mode=0o700, exist_ok=True)
    info = os.lstat(root)
    if not stat.S_ISDIR(info.st_mode) or info.st_uid != os.getuid() or info.st_mode & 0o077:
        raise RuntimeError(f"{root} is not a private directory of this user")
    directory = root / host_name
    shutil.rmtree(directory, ignore_errors=True)
    directory.mkdir(mode=0o700)
    return directory


def unpack(environ: MutableMapping[str, str], host_name: str) -> Path | None:
    """Write the packed files into this node's private directory for ``host_name`` and point
    their variables there; the directory, or None when nothing was packed."""
    packed = [name for name in FILE_VARIABLES if PACKED_PREFIX + name in environ]
    if not packed:
        return None
    directory = _private_directory(host_name)
    for name in packed:
        suffix, _, content = environ.pop(PACKED_PREFIX + name).partition(":")
        file = directory / (name.removeprefix("ZENRL_").lower() + suffix)
        descriptor = os.open(file, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(descriptor, "wb") as out:
            out.write(base64.b64decode(content, validate=True))
        environ[name] = str(file)
    return directory
