"""Load test of ``saaf serve`` with locust: robots asking for objects, answering clarification questions
and fetching masks, plus a share of abusive requests that must all be refused with a 4xx.

    saaf serve RUN --port 8000 &
    locust -f benchmarks/locustfile.py --host http://127.0.0.1:8000 --headless -u 20 -r 5 -t 60s \\
        --csv benchmarks/results/locust

A server of many runs (``saaf serve RUNS_DIR``) is recognised by its /health: each task then draws one
of the scenes of GET /scenes (routes under /scenes/{id}/), so that with more scenes than
``--max-loaded`` the run cache's evictions and reloads are part of what is measured.

Queries come from the scene's own labels (GET /health gives the view count; texts are read from
``SAAF_LOCUST_TEXTS``, a comma-separated list, default a few table-top objects). A request counts as a
failure when a well-formed one gets anything but 200 (or 429/503: the server's documented session
limits) or an abusive one gets anything but 4xx. Set ``SAAF_TOKEN`` when the server requires a token.
"""

from __future__ import annotations

import os
import random

from locust import HttpUser, between, task

TEXTS = [
    t.strip() for t in os.environ.get("SAAF_LOCUST_TEXTS", "apple,red apple,green apple,duck,mug").split(",")
]
LIMITED = (429, 503)  # per-client and global session caps: documented refusals, not failures


class Robot(HttpUser):
    wait_time = between(0.1, 0.5)

    def on_start(self) -> None:
        token = os.environ.get("SAAF_TOKEN")
        if token:
            self.client.headers["Authorization"] = f"Bearer {token}"
        with self.client.get("/health", catch_response=True) as r:
            health = r.json() if r.status_code == 200 else {}
        if "scenes" in health:  # saaf serve RUNS_DIR: (route prefix, views) of every scene
            scenes = self.client.get("/scenes", name="/scenes").json()["scenes"]
            self.scenes = [(f"/scenes/{s['id']}", int(s["views"])) for s in scenes]
            self.name = "/scenes/[id]"
        else:
            self.scenes = [("", int(health.get("views", 1)))]
            self.name = ""
        self.pick()

    def pick(self) -> None:
        """The scene of the next task (a server of many runs: any of them, so the run cache works)."""
        self.prefix, self.views = random.choice(self.scenes)

    @task(6)
    def query_and_clarify(self) -> None:
        self.pick()
        view = random.randrange(self.views)
        body = {"text": random.choice(TEXTS), "view": view}
        with self.client.post(
            f"{self.prefix}/query", json=body, name=f"{self.name}/query", catch_response=True
        ) as r:
            if r.status_code in LIMITED:
                r.success()
                return
            if r.status_code != 200:
                r.failure(f"status {r.status_code}")
                return
            answer = r.json()
        if answer["kind"] == "question":
            reply = {
                "session_id": answer["session_id"],
                "reply": str(random.randint(1, len(answer["candidates"]))),
            }
            with self.client.post(
                f"{self.prefix}/clarify", json=reply, name=f"{self.name}/clarify", catch_response=True
            ) as r:
                if r.status_code != 200:
                    r.failure(f"status {r.status_code}")
                    return
                answer = r.json()
        if answer.get("mask_png"):
            self.client.get(answer["mask_png"], name=f"{self.name}/views/[i].png?track_id")

    @task(1)
    def view_png(self) -> None:
        self.pick()
        self.client.get(
            f"{self.prefix}/views/{random.randrange(self.views)}.png", name=f"{self.name}/views/[i].png"
        )

    @task(1)
    def abuse(self) -> None:
        """Requests that must be refused (4xx), never answered and never a 5xx."""
        bad = random.choice(
            [
                ("/query", b'{"text": "\\ud800"}'),
                ("/query", b'{"text": "duck", "view": 1e400}'),
                ("/query", b'{"text": "duck", "view": false}'),
                ("/query", b'{"text": "' + b"a" * 70_000 + b'"}'),
                ("/clarify", b'{"session_id": "' + b"0" * 32 + b'", "reply": "2"}'),
                ("/query", b"\xff\xfe not json"),
            ]
        )
        path, data = bad
        headers = {"content-type": "application/json"}
        name = f"{self.name}{path} (bad)"
        with self.client.post(
            self.prefix + path, data=data, headers=headers, name=name, catch_response=True
        ) as r:
            if 400 <= r.status_code < 500:
                r.success()
            else:
                r.failure(f"bad input answered {r.status_code}")
