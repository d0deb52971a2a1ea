"""Per-host actor identities for the router's access control.

``deploy/zenoh/router-acl.json5`` gives all actors one username, ``actor``: the router then
knows that a put comes from *an* actor, not from which, so one actor machine could publish
under another's actor ids. With ``ZENRL_ACL_ACTOR_HOSTS=a1,a2`` the router rewrites those rules
when it starts: each host gets its own username ``actor-<host>``, and the rules whose keys carry
an actor id (experience puts and liveliness tokens) are narrowed for that username to ids that
start with ``actor-<host>-`` (a zenoh ``$*`` chunk wildcard), which is what an actor started with
``ZENRL_HOST_LABEL=<host>`` makes up (``services/common/jobs.py``). The shared ``actor`` username
is dropped: the dictionary file needs an ``actor-<host>:password`` line per host instead.

What it cannot do: bind an identity to a job. Actors are a shared pool and move between jobs, so
the job segment of their keys stays ``*``.
"""

from __future__ import annotations

import copy
import re
from collections.abc import Sequence
from typing import Any

ACTOR = "actor"
# The rules whose key expressions end in the actor's own id (the last chunk, a ``*``).
OWN_ID_RULES = ("actor-publish", "actor-serve", "actor-liveliness")
_HOST = re.compile(r"[A-Za-z0-9_]([A-Za-z0-9_.]{0,30}[A-Za-z0-9_])?")


def actor_username(host: str) -> str:
    return f"{ACTOR}-{host}"


def check_host(host: str) -> str:
    """A host label that can name a username and start an actor id (no ``-``: the id's next
    chunk starts after the label's dash, so ``a1`` must not match ``a1-b``'s ids)."""
    if not _HOST.fullmatch(host):
        raise ValueError(
            f"actor host {host!r}: use letters, digits, '_' and inner '.', up to 32 characters"
        )
    return host


def per_host_actor_rules(acl: dict[str, Any], hosts: Sequence[str]) -> dict[str, Any]:
    """``acl`` (a zenoh ``access_control`` section with zenrl's ``actor`` subject, policy and
    rules) with one identity per host in place of the shared ``actor`` one."""
    if not hosts:
        raise ValueError("no actor hosts given")
    for host in hosts:
        check_host(host)
    if len(set(hosts)) != len(hosts):
        raise ValueError(f"actor hosts repeat: {list(hosts)}")
    out = copy.deepcopy(acl)
    rules = {rule["id"]: rule for rule in out["rules"]}
    missing = [name for name in OWN_ID_RULES if name not in rules]
    policy = next((p for p in out["policies"] if p["id"] == ACTOR), None)
    if missing or policy is None:
        raise ValueError(f"access_control has no {ACTOR!r} policy or rules {missing}")
    shared = [name for name in policy["rules"] if name not in OWN_ID_RULES]
    out["subjects"] = [s for s in out["subjects"] if s["id"] != ACTOR]
    out["policies"] = [p for p in out["policies"] if p["id"] != ACTOR]
    for host in hosts:
        user = actor_username(host)
        own = []
        for name in OWN_ID_RULES:
            rule = copy.deepcopy(rules[name])
            rule["id"] = f"{name}@{host}"  # '@' is never in a host: no clash with other ids
            rule["key_exprs"] = [_own_ids(key, host) for key in rule["key_exprs"]]
            out["rules"].append(rule)
            own.append(rule["id"])
        out["subjects"].append({"id": user, "usernames": [user]})
        out["policies"].append({"id": user, "subjects": [user], "rules": shared + own})
    return out


def _own_ids(key: str, host: str) -> str:
    head, _, last = key.rpartition("/")
    if last != "*":
        raise ValueError(f"rule key {key!r} does not end in an actor id wildcard")
    return f"{head}/{actor_username(host)}-$*"
