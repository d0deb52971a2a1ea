"""A small HTTP client for the job API, used by ``zenrl train``."""

from __future__ import annotations

import ssl
import time
from typing import Any

import httpx


class ApiError(RuntimeError):
    pass


class ApiClient:
    def __init__(
        self, base_url: str, token: str = "", timeout: float = 10.0, verify: str | bool = True
    ) -> None:
        """``verify``: for an https API, the CA file (PEM) its certificate is checked against, or
        True for the system's CAs."""
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        checked: ssl.SSLContext | bool
        if isinstance(verify, str):
            try:
                checked = ssl.create_default_context(cafile=verify)
            except (OSError, ssl.SSLError) as exc:
                raise ApiError(f"cannot use {verify} as the API's CA certificate: {exc}") from None
        else:
            checked = verify
        self._http = httpx.Client(
            base_url=base_url, headers=headers, timeout=timeout, verify=checked
        )

    def healthy(self) -> bool:
        try:
            return self._http.get("/healthz").status_code == 200
        except httpx.HTTPError:
            return False

    def submit(
        self, experiment: dict[str, Any], seed: int | None = None, actors: int | None = None
    ) -> dict[str, Any]:
        response = self._http.post(
            "/jobs", json={"experiment": experiment, "seed": seed, "actors": actors}
        )
        if response.status_code >= 400:
            raise ApiError(f"job refused ({response.status_code}): {response.text}")
        return dict(response.json())

    def jobs(self) -> list[dict[str, Any]]:
        response = self._http.get("/jobs")
        if response.status_code >= 400:
            raise ApiError(f"GET /jobs failed ({response.status_code}): {response.text}")
        return [dict(job) for job in response.json()]

    def job(self, job_id: str) -> dict[str, Any]:
        response = self._http.get(f"/jobs/{job_id}")
        if response.status_code >= 400:
            raise ApiError(f"GET /jobs/{job_id} failed ({response.status_code}): {response.text}")
        return dict(response.json())

    def curve(self, job_id: str) -> dict[str, Any]:
        """The job's episodes and evaluations (``GET /jobs/{id}/curve``)."""
        return dict(self._get_json(f"/jobs/{job_id}/curve"))

    def learner_metrics(self, job_id: str) -> list[dict[str, Any]]:
        """The learner's metrics after each update (``GET /jobs/{id}/metrics``)."""
        return [dict(point) for point in self._get_json(f"/jobs/{job_id}/metrics")]

    def _get_json(self, path: str) -> Any:
        try:
            response = self._http.get(path)
        except httpx.HTTPError as exc:
            raise ApiError(f"GET {path}: no answer from the API ({exc})") from None
        if response.status_code >= 400:
            raise ApiError(f"GET {path} failed ({response.status_code}): {response.text}")
        return response.json()

    def stop(self, job_id: str) -> None:
        self._http.post(f"/jobs/{job_id}/stop")

    def wait(self, job_id: str, timeout: float, on_update: Any = None) -> dict[str, Any]:
        """Poll the job until it is done, failed or stopped; ``TimeoutError`` past ``timeout``."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                job = self.job(job_id)
            except httpx.HTTPError:
                job = None  # the API may restart; keep polling until the deadline
            if job is not None:
                if on_update is not None:
                    on_update(job)
                if job["state"] in ("done", "failed", "stopped"):
                    return job
            if time.monotonic() >= deadline:
                raise TimeoutError(f"job {job_id} not finished within {timeout:.0f} s")
            time.sleep(0.5)

    def close(self) -> None:
        self._http.close()
