"""Issue 29, "Show it": a schemathesis run in the suite, in process (ASGI), at a CI-friendly size.

The app runs over a real :class:`app.service.Service` whose store holds, besides a good session (with one rollout
record and a finished job), sessions whose ``session.json`` parses but is damaged the ways ``app.store.meta_problem``
checks (unknown task, string seed, string camera, camera at 1e308, bad obstacles, non-object rollout entry, notes
not a string, NaN, Infinity, a JSON list, truncated). Path parameters are drawn from those real ids as well as from
schemathesis' own strings, so the damaged files are reached by every session route. Every answer is checked: no
5xx (the one documented exception: ``POST /api/screenshots`` answers 503 when no renderer runs, as here) and no
response that breaks the operation's response schema. The stateful run follows the links schemathesis infers
from the schema (dependency analysis: e.g. ``POST /api/sessions`` -> ``id`` -> ``GET /api/sessions/{sid}``).

Bigger runs: ``bench/api_fuzz.py`` (the CLI against a live ``defwam serve``).
"""

from __future__ import annotations

import json
import os
import sys
import time

import pytest

schemathesis = pytest.importorskip("schemathesis")  # a test dependency (pyproject [test])

from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.errors import Unsatisfiable  # noqa: E402
from schemathesis.generation.modes import GenerationMode  # noqa: E402
from schemathesis.specs.openapi.checks import response_schema_conformance  # noqa: E402

from app import recording  # noqa: E402
from app.api import create_app  # noqa: E402
from app.backend import Backend  # noqa: E402
from app.service import Service  # noqa: E402
from app.testing import tiny_checkpoint  # noqa: E402

BASE = "http://127.0.0.1"  # the guard only takes loopback Host names
EXAMPLES = int(os.environ.get("DEFWAM_ST_EXAMPLES", 25))  # per operation; ~25 operations
SEEN: dict[str, int] = {"cases": 0, "5xx": 0}
STATUS: dict[int, int] = {}
LINKS: list[str] = []

DAMAGED = {  # label -> (edit of the good meta, or raw text)
    "unknown-task": {"task": "cloth"},
    "string-seed": {"seed": "3"},
    "string-camera": {"camera": "top"},
    "camera-far": {"camera": {"position": [1e308, 0, 0], "look_at": [0, 0, 0], "fov": 50}},
    "bad-obstacles": {"obstacles": [1, 2]},
    "rollout-entry": {"rollouts": ["r1"]},
    "notes-object": {"notes": {"a": 1}},
}


def _wait_job(svc: Service, jid: str, timeout: float = 120.0) -> dict:
    t0 = time.time()
    while time.time() - t0 < timeout:
        j = svc.job(jid)
        if j["status"] in ("done", "failed", "cancelled"):
            return j
        time.sleep(0.1)
    raise TimeoutError(jid)


@pytest.fixture(scope="module")
def fuzz_env(tmp_path_factory):
    root = tmp_path_factory.mktemp("st")
    ck = root / "ck"
    tiny_checkpoint(ck)
    svc = Service(root / "sessions", ck, backend=Backend(), max_pending_jobs=8)
    good = svc.create_session("rope", name="good")["id"]
    job = svc.submit_rollouts(good, max_steps=1)[0]
    done = _wait_job(svc, job.id)
    assert done["status"] == "done", done
    rid = done["rollout_id"]
    ids = {"sid": [good], "rid": [rid], "job_id": [job.id]}
    text = (svc.store.root / good / "session.json").read_text()
    raw = {"nan": text.replace('"seed": ', '"seed": NaN, "x": ', 1),
           "infinity": text.replace('"created": ', '"created": Infinity, "y": ', 1),
           "json-list": '["not", "a", "session"]', "truncated": text[: len(text) // 2]}
    for label in list(DAMAGED) + list(raw):
        sid = svc.fork_session(good, name=label)["id"]
        sj = svc.store.root / sid / "session.json"
        if label in DAMAGED:
            sj.write_text(json.dumps({**json.loads(sj.read_text()), **DAMAGED[label]}))
        else:
            sj.write_text(raw[label].replace(good, sid))
        ids["sid"].append(sid)
    listed = {s["id"]: s for s in svc.list_sessions()}
    assert sum(1 for s in ids["sid"] if listed[s].get("broken")) == len(ids["sid"]) - 1
    yield svc, ids
    for j in svc.jobs.list():
        svc.jobs.cancel(j.id)
    svc.shutdown(timeout=5)


@pytest.fixture(scope="module")
def api_schema(fuzz_env):
    svc, ids = fuzz_env
    app = create_app(svc)
    schema = schemathesis.openapi.from_asgi("/openapi.json", app, headers={"host": "127.0.0.1"})
    schema.config.update(base_url=BASE)

    real = {k: st.sampled_from(v) for k, v in ids.items()}

    @schema.hook
    def before_generate_case(ctx, strategy):
        """Half the cases get real ids in their path and body (the good session, each damaged one, a real rollout
        and job); rollouts kept short (at most 2 steps: accepted ones run in the service's worker thread)."""
        return st.builds(_mix, strategy, st.fixed_dictionaries(real), st.integers(0, 2))

    return schema


def _mix(case, pick, use):
    """``use`` 1 or 2: real ids into ``case`` (not for DELETE, which would remove the fixtures; deleting a damaged session is in
    tests/test_api_hardening.py), and ``max_steps`` capped at 2."""
    if use and case.method.upper() != "DELETE":
        if isinstance(case.path_parameters, dict):
            case.path_parameters = {**case.path_parameters, **{k: v for k, v in pick.items() if k in case.path_parameters}}
        if isinstance(case.body, dict):
            for k, real_key in (("session_id", "sid"), ("rollout_id", "rid")):
                if k in case.body:
                    case.body = {**case.body, k: pick[real_key]}
            if "session_id" in case.body and use == 2:  # newest checkpoint, session goal: a rollout that can start
                case.body = {k: v for k, v in case.body.items() if k not in ("checkpoint", "goals", "steering", "seeds")}
    if isinstance(case.body, dict) and isinstance(case.body.get("max_steps"), int) and not isinstance(case.body["max_steps"], bool):
        case.body = {**case.body, "max_steps": max(1, min(case.body["max_steps"], 2))}
    return case


def _check(case, response) -> None:
    SEEN["cases"] += 1
    STATUS[response.status_code] = STATUS.get(response.status_code, 0) + 1
    if response.status_code >= 500:
        no_renderer = (case.operation.label == "POST /api/screenshots" and response.status_code == 503
                       and "renderer" in response.text)
        # the documented 501 of a .rrd recording on a server without the optional rerun-sdk (extra defwam[rerun])
        no_rerun = (response.status_code == 501 and "recording" in case.operation.label
                    and recording.rerun_missing() is not None and "rerun-sdk" in response.text)
        if not (no_renderer or no_rerun):
            SEEN["5xx"] += 1
            raise AssertionError(f"{case.operation.label} -> {response.status_code}: {response.text[:500]}\n"
                                 f"{case.as_curl_command()}")
    case.validate_response(response, checks=[response_schema_conformance])


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
def test_schemathesis_no_5xx_no_schema_violation(api_schema, mode):
    """Every operation, schema-valid (positive) and schema-breaking (negative) requests. (schemathesis' own
    pytest loader, ``from_fixture``, fails under pytest 9 (``Function._nodeid``), so the operations' strategies
    are run with hypothesis here.)"""
    ops = [r.ok() for r in api_schema.get_all_operations()]
    assert len(ops) >= 20
    n0, tried = SEEN["cases"], 0
    for op in ops:
        @given(op.as_strategy(generation_mode=mode))
        @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                  suppress_health_check=list(HealthCheck), phases=[Phase.explicit, Phase.generate])
        def run(case):
            _check(case, case.call())

        try:
            run()
            tried += 1
        except Unsatisfiable:  # negative: an operation without parameters or body has nothing to break
            assert mode == GenerationMode.NEGATIVE, op.label
    assert tried >= (len(ops) if mode == GenerationMode.POSITIVE else 12), (mode, tried)
    assert SEEN["cases"] - n0 >= tried * min(EXAMPLES, 3), SEEN


def test_schemathesis_stateful_links(api_schema, fuzz_env):
    """Stateful: sequences along the inferred links (created sessions, forks, jobs, rollouts) with the same checks."""
    workflow = api_schema.as_state_machine()
    links = sorted(f"{t.source.label} -> {t.target.label}" for op in workflow._transitions.operations.values()
                   for t in op.outgoing)
    assert len(links) >= 5, links  # inferred: the FastAPI schema declares no OpenAPI links itself
    LINKS[:] = links
    n0 = SEEN["cases"]

    class Workflow(workflow):
        def validate_response(self, response, case, **kw):
            _check(case, response)

    Workflow.TestCase.settings = settings(max_examples=30, stateful_step_count=6, deadline=None, derandomize=True,
                                          database=None, suppress_health_check=list(HealthCheck))
    Workflow.TestCase().runTest()
    assert SEEN["cases"] - n0 >= 30, SEEN


def test_schemathesis_totals(fuzz_env):
    """Runs after the two above (file order): enough cases, damaged sessions reached, 0 server errors."""
    if SEEN["cases"] == 0:
        pytest.skip("run with the schemathesis tests above")
    assert SEEN["5xx"] == 0
    assert SEEN["cases"] >= 300, SEEN
    assert STATUS.get(409, 0) > 0, STATUS  # damaged sessions answered 409 ("damaged ...")
    print(f"schemathesis: {SEEN['cases']} cases, statuses {dict(sorted(STATUS.items()))}, {len(LINKS)} links: {LINKS}",
          file=sys.stderr)
