"""The bus's files carried by value to Ray nodes (services/ray_stack/bus_files.py)."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from services.ray_stack import bus_files


def test_files_travel_by_value_and_land_private_on_the_node(tmp_path: Path) -> None:
    (tmp_path / "ca.pem").write_bytes(b"-----BEGIN CERTIFICATE-----\nabc\n")
    (tmp_path / "client.json5").write_text('{ mode: "client" }\n')
    env = {
        "ZENRL_TLS_ROOT_CA": str(tmp_path / "ca.pem"),
        "ZENRL_ZENOH_CONFIG": str(tmp_path / "client.json5"),
        "ZENRL_PASSWORD": "pw",
    }
    packed = bus_files.pack(env)
    assert "ZENRL_TLS_ROOT_CA" not in packed and packed["ZENRL_PASSWORD"] == "pw"
    assert str(tmp_path) not in "".join(packed.values())  # no path of this machine travels
    (tmp_path / "ca.pem").unlink()  # the node has none of our files
    landed = dict(packed)
    directory = bus_files.unpack(landed, f"zenrl-test-{os.getpid()}")
    try:
        assert directory is not None
        assert not any(k.startswith(bus_files.PACKED_PREFIX) for k in landed)
        ca, config = Path(landed["ZENRL_TLS_ROOT_CA"]), Path(landed["ZENRL_ZENOH_CONFIG"])
        assert ca.read_bytes() == b"-----BEGIN CERTIFICATE-----\nabc\n"
        assert config.suffix == ".json5"  # zenoh reads the format from the name
        assert config.read_text() == '{ mode: "client" }\n'
        assert stat.S_IMODE(directory.stat().st_mode) == 0o700
        assert stat.S_IMODE(ca.stat().st_mode) == 0o600
        again = bus_files.unpack(dict(packed), f"zenrl-test-{os.getpid()}")  # a restart
        assert again == directory and sorted(p.name for p in directory.iterdir()) == sorted(
            [ca.name, config.name]
        )
    finally:
        if directory is not None:
            for file in directory.iterdir():
                file.unlink()
            directory.rmdir()


def test_nothing_packed_nothing_written_and_bad_paths_are_named(tmp_path: Path) -> None:
    assert bus_files.unpack({"ZENRL_USER": "actor"}, "zenrl-test-none") is None
    with pytest.raises(RuntimeError, match="ZENRL_TLS_CERT=.*cannot read"):
        bus_files.pack({"ZENRL_TLS_CERT": str(tmp_path / "missing.pem")})
    big = tmp_path / "big.pem"
    big.write_bytes(b"x" * (bus_files.MAX_FILE_BYTES + 1))
    with pytest.raises(RuntimeError, match="more than"):
        bus_files.pack({"ZENRL_TLS_KEY": str(big)})
