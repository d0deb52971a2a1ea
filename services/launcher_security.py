"""The bus identities of a locked-down embedded stack (docs/scale-out.md): a username and
password per role (per actor host with ``actor_hosts``), and optionally test certificates so
that every link is mutual TLS. :class:`BusSecurity` turns them into each service's ``ZENRL_*``
variables; ``services/launcher.py`` starts the stack with them.
"""

from __future__ import annotations

import secrets
import shutil
import subprocess
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from services.common.acl import actor_username, check_host

REPO = Path(__file__).resolve().parents[1]
ZENOH_CONFIG_DIR = REPO / "deploy" / "zenoh"
SERVICE_ROLES = {"api": "api", "learner": "learner", "evaluator": "evaluator", "sim_actor": "actor"}
"""The bus identity (username, certificate) each service signs in with."""
BUS_IDENTITY_VARIABLES = (
    "ZENRL_ZENOH_CONFIG",
    "ZENRL_AUTH_DICTIONARY",
    "ZENRL_USER",
    "ZENRL_PASSWORD",
    "ZENRL_TLS_ROOT_CA",
    "ZENRL_TLS_CERT",
    "ZENRL_TLS_KEY",
    "ZENRL_HOST_LABEL",
)


@dataclass(frozen=True)
class BusSecurity:
    """Credentials and rules for a locked-down stack bus.

    ``passwords`` maps each username to its password, which the router's ``auth_dictionary``
    file lists: a role of :data:`SERVICE_ROLES` each, except that with ``actor_hosts`` every
    actor host has its own username ``actor-<host>`` instead of the shared ``actor``
    (``services/common/acl.py``). ``certs`` is a ``deploy/make-test-certs.sh`` directory;
    without it the links stay plain TCP (authenticated and access-controlled all the same).
    """

    auth_dictionary: Path
    passwords: Mapping[str, str]
    certs: Path | None = None
    actor_hosts: tuple[str, ...] = ()
    router_config: Path = ZENOH_CONFIG_DIR / "router-acl.json5"
    client_config: Path = ZENOH_CONFIG_DIR / "client.json5"

    @classmethod
    def generate(
        cls,
        directory: Path,
        tls: bool = True,
        router_names: Sequence[str] = (),
        actor_hosts: Sequence[str] = (),
    ) -> BusSecurity:
        """Fresh random passwords, and with ``tls`` fresh test certificates, under ``directory``
        (readable by its owner only). ``router_names`` are subjectAltNames the router's
        certificate holds besides localhost, e.g. ``IP:10.0.0.2`` for clients on other hosts."""
        directory.mkdir(parents=True, exist_ok=True)
        directory.chmod(0o700)
        users = sorted(set(SERVICE_ROLES.values()) - ({"actor"} if actor_hosts else set()))
        users += [actor_username(check_host(host)) for host in actor_hosts]
        passwords = {user: secrets.token_urlsafe(18) for user in users}
        dictionary = directory / "users.txt"
        dictionary.write_text("".join(f"{user}:{word}\n" for user, word in passwords.items()))
        dictionary.chmod(0o600)
        certs = None
        if tls:
            if shutil.which("openssl") is None:
                raise RuntimeError("a TLS bus needs openssl to make its test certificates")
            certs = directory / "tls"
            subprocess.run(
                ["sh", str(REPO / "deploy" / "make-test-certs.sh"), str(certs), *router_names],
                check=True,
                capture_output=True,
                timeout=120,
            )
        return cls(dictionary, passwords, certs, tuple(actor_hosts))

    @property
    def scheme(self) -> str:
        return "tls" if self.certs is not None else "tcp"

    def environment(self, service: str, host: str = "") -> dict[str, str]:
        """The ``ZENRL_*`` variables that put ``service`` on this bus; an actor on a bus with
        ``actor_hosts`` signs in as its ``host``, and names it in its ids."""
        name = "router" if service == "router" else SERVICE_ROLES[service]
        user = name
        env: dict[str, str] = {}
        if name == "actor" and self.actor_hosts:
            if host not in self.actor_hosts:
                raise ValueError(f"actor host {host!r} is not one of {list(self.actor_hosts)}")
            user = actor_username(host)
            env.update(ZENRL_HOST_LABEL=host)
        if self.certs is not None:
            env.update(
                ZENRL_TLS_ROOT_CA=str(self.certs / "ca.pem"),
                ZENRL_TLS_CERT=str(self.certs / f"{name}.pem"),
                ZENRL_TLS_KEY=str(self.certs / f"{name}-key.pem"),
            )
        if service == "router":
            env.update(
                ZENRL_ZENOH_CONFIG=str(self.router_config),
                ZENRL_AUTH_DICTIONARY=str(self.auth_dictionary),
            )
            if self.actor_hosts:
                env.update(ZENRL_ACL_ACTOR_HOSTS=",".join(self.actor_hosts))
        else:
            env.update(
                ZENRL_ZENOH_CONFIG=str(self.client_config),
                ZENRL_USER=user,
                ZENRL_PASSWORD=self.passwords[user],
            )
        return env
