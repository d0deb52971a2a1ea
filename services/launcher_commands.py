"""The command line of every service, shared by the local launcher and the compose file's test.

``deploy/docker-compose.yml`` runs exactly these commands (its test checks that), so the
end-to-end tests exercise what compose starts.
"""

from __future__ import annotations

SERVICE_COMMANDS: dict[str, list[str]] = {
    "router": ["zenrl", "router"],
    "api": ["zenrl", "api"],
    "learner": ["zenrl", "learner"],
    "evaluator": ["zenrl", "evaluator"],
    "sim_actor": ["zenrl", "actor"],
}
