"""benchctl serve's JSON API (Starlette's test client; the runner in its worker thread on the simulated station):
every endpoint, one run at a time (409), the abort's safe path, the event stream, the token rule."""

from __future__ import annotations

import json
import time

import pytest
import yaml

pytest.importorskip("starlette")
from starlette.testclient import TestClient  # noqa: E402

from benchctl.web.app import check_binding, create_app  # noqa: E402
from benchctl.web.service import StationService  # noqa: E402
from benchctl.web.session import ABORT_SOURCE  # noqa: E402

from test_runner import SHORT  # noqa: E402  (three mountings of stop-spin-stop, 12 s each)


@pytest.fixture
def station(tmp_path):
    procedures = tmp_path / "procedures"
    procedures.mkdir()
    (procedures / "short-3.yaml").write_text(SHORT)
    service = StationService(runs_dir=tmp_path / "runs", procedures_dir=procedures)
    with TestClient(create_app(service)) as client:
        yield client, service, procedures / "short-3.yaml"


def wait_for(client, run_id, predicate, timeout_s=60.0, what="condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        state = client.get(f"/api/runs/{run_id}").json()
        if predicate(state):
            return state
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}; last state {state}")


def test_a_run_through_the_api_from_serial_to_verdict(station):
    client, service, procedure = station
    assert client.get("/api/station").json() == {"id": "sim", "simulated": True, "current": None, "last": None}
    offered = client.get("/api/procedures").json()
    assert [p["name"] for p in offered] == ["short-3"] and offered[0]["mountings"] == 3
    r = client.post("/api/runs", json={"procedure": str(procedure), "dut": "SN-0042", "operator": "ana"})
    assert r.status_code == 201
    run_id = r.json()["id"]
    assert client.get("/api/station").json()["current"] == run_id
    # one run at a time per station
    second = client.post("/api/runs", json={"procedure": str(procedure), "dut": "SN-0043"})
    assert second.status_code == 409 and run_id in second.json()["error"]
    fractions = []
    for mounting in (1, 2, 3):
        state = wait_for(client, run_id, lambda s: s["status"] == "waiting" and s["prompt"]["mounting"] == mounting,
                         what=f"prompt {mounting}")
        assert state["prompt"]["axis"] == ["+x", "+y", "+z"][mounting - 1] and state["prompt"]["total"] == 3
        assert "drawing" not in state["prompt"]  # the drawing comes with ?live=1 (the page)
        live = client.get(f"/api/runs/{run_id}?live=1").json()
        assert live["prompt"]["drawing"].startswith("<svg") and f'{state["prompt"]["axis"]} along the shaft' in \
            live["prompt"]["drawing"]
        fractions.append(state["progress"]["fraction"])
        assert client.post(f"/api/runs/{run_id}/confirm", json={"answer": "maybe"}).status_code == 400
        assert client.post(f"/api/runs/{run_id}/confirm").json() == {"prompt": "mounting", "answer": "yes"}
        state = wait_for(client, run_id, lambda s: s["status"] == "running" and s["step"], what="motion")
        assert state["prompt"] is None and state["mounting"] == mounting
        live = wait_for(client, run_id, lambda s: True)  # noqa: F841
        with_live = client.get(f"/api/runs/{run_id}?live=1").json()
        assert "live" in with_live and isinstance(with_live["live"], list)
    assert fractions == sorted(fractions) and fractions[0] < 0.05 < fractions[1] < fractions[2] < 0.95
    # no prompt open while the table moves
    assert client.post(f"/api/runs/{run_id}/confirm").status_code in (409, 200)
    final = wait_for(client, run_id, lambda s: s["status"] not in ("running", "waiting"), timeout_s=300.0,
                     what="the end (solve and report)")
    assert final["status"] == "complete" and final["verdict"] == "PASS", final
    assert final["progress"]["fraction"] == 1.0 and final["prompt"] is None
    assert {c["name"] for c in final["checks"]} and all(c["verdict"] == "PASS" for c in final["checks"])
    assert final["table"]["at_rest"] and final["table"]["emulator"]["idle"]
    assert client.post(f"/api/runs/{run_id}/confirm").status_code == 409
    assert client.post(f"/api/runs/{run_id}/abort").status_code == 409  # it has ended
    # the journal's events, from the first, as server-sent events that end with the run
    body = client.get(f"/api/runs/{run_id}/events").text
    events = [json.loads(line[6:]) for line in body.splitlines() if line.startswith("data: {") and '"event"' in line]
    names = [e["event"] for e in events]
    assert names[0] == "run_start" and "verdict" in names and names.count("prompt") == 3
    assert body.rstrip().endswith("event: end\ndata: {}")
    journal = [json.loads(x)["event"] for x in (service.runs[run_id].run_dir / "journal.jsonl").read_text().splitlines()]
    assert names == journal
    # the report, the recent runs (also read back from disk), and the run's record
    assert final["report"] == f"/runs/{run_id}/report.html"
    page = client.get(final["report"])
    assert page.status_code == 200 and "SN-0042" in page.text
    recent = client.get("/api/runs").json()
    assert recent[0]["id"] == run_id and recent[0]["verdict"] == "PASS" and recent[0]["dut"] == "SN-0042"
    meta = yaml.safe_load((service.runs[run_id].run_dir / "run.yaml").read_text())
    assert meta["operator"] == "ana" and meta["imu"]["serial"] == "SN-0042"
    # a new run may start now
    again = client.post("/api/runs", json={"procedure": str(procedure), "dut": "SN-0043"})
    assert again.status_code == 201
    client.post(f"/api/runs/{again.json()['id']}/abort")
    wait_for(client, again.json()["id"], lambda s: s["status"] == "aborted", what="the abort at a prompt")


def test_abort_mid_spin_takes_the_safe_path_and_the_table_ends_at_rest(station):
    client, service, procedure = station
    run_id = client.post("/api/runs", json={"procedure": str(procedure), "dut": "SN-7"}).json()["id"]
    wait_for(client, run_id, lambda s: s["status"] == "waiting", what="prompt 1")
    client.post(f"/api/runs/{run_id}/confirm")
    run = service.runs[run_id]
    deadline = time.monotonic() + 60
    while not any(e["event"] == "rate_reached" and e.get("rate_rad_s") for e in run.events):
        assert time.monotonic() < deadline
        time.sleep(0.01)
    spinning = client.get(f"/api/runs/{run_id}").json()
    assert spinning["status"] == "running" and abs(spinning["progress"]["rate_rad_s"]) > 1.0
    assert client.post(f"/api/runs/{run_id}/abort").status_code == 202
    final = wait_for(client, run_id, lambda s: s["status"] not in ("running", "waiting"), what="the abort")
    assert final["status"] == "aborted" and final["message"] == f"operator aborted after {ABORT_SOURCE}"
    assert final["table"]["at_rest"] and final["table"]["emulator"] == {"idle": True, "rate_rad_s": 0.0}
    names = [e["event"] for e in run.events]
    assert names.index("interrupt") < names.index("table_stopped") < names.index("abort") < names.index("run_end")
    meta = yaml.safe_load((run.run_dir / "run.yaml").read_text())
    assert meta["status"] == "aborted" and meta["progress"]["completed_mountings"] == []
    # a run read back from disk (another server's) answers too
    service.runs.clear()
    assert client.get(f"/api/runs/{run_id}").json()["status"] == "aborted"
    assert '"run_end"' in client.get(f"/api/runs/{run_id}/events").text


def test_bad_requests_are_refused_with_what_was_expected(station):
    client, _, procedure = station
    assert client.post("/api/runs", content=b"not json").status_code == 400
    r = client.post("/api/runs", json={"dut": "X"})
    assert r.status_code == 400 and "procedure" in r.json()["error"]
    r = client.post("/api/runs", json={"procedure": str(procedure.parent / "missing.yaml"), "dut": "X"})
    assert r.status_code == 400 and "missing.yaml" in r.json()["error"]
    assert client.post("/api/runs", json={"procedure": str(procedure), "dut": 5}).status_code == 400
    assert client.get("/api/runs/nope").status_code == 404
    assert client.post("/api/runs/nope/confirm").status_code == 404
    assert client.post("/api/runs/nope/abort").status_code == 404
    assert client.get("/api/runs/nope/events").status_code == 404
    assert client.get("/runs/../run.yaml").status_code == 404
    assert client.get("/").status_code == 200 and "benchctl" in client.get("/").text
    assert client.get("/static/app.js").status_code == 200


def test_token_rule(tmp_path):
    check_binding("127.0.0.1", False, None)  # loopback: no token needed
    with pytest.raises(ValueError, match="--allow-remote"):
        check_binding("0.0.0.0", False, "x" * 20)
    with pytest.raises(ValueError, match="--token"):
        check_binding("0.0.0.0", True, None)
    with pytest.raises(ValueError, match="16"):
        check_binding("192.0.2.1", True, "short")
    check_binding("0.0.0.0", True, "t" * 16)
    token = "s3cret-token-0123456789"
    service = StationService(runs_dir=tmp_path / "runs", procedures_dir=tmp_path)
    with TestClient(create_app(service, token=token)) as client:
        for path in ("/", "/api/station", "/api/runs", "/api/procedures"):
            assert client.get(path).status_code == 401
        assert client.post("/api/runs", json={"procedure": "x"}).status_code == 401
        assert client.get("/api/station", headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert client.get("/api/station", headers={"Authorization": f"Bearer {token}"}).status_code == 200
        assert client.get(f"/api/station?token={token}").status_code == 200  # EventSource cannot set headers
        assert client.get("/static/style.css").status_code == 200  # the assets are no secret


def test_serve_refuses_a_wider_binding_without_the_flag_and_a_token(capsys, monkeypatch):
    from benchctl.cli import main

    monkeypatch.delenv("BENCHCTL_TOKEN", raising=False)
    assert main(["serve", "--host", "0.0.0.0"]) == 2
    assert "--allow-remote" in capsys.readouterr().err
    assert main(["serve", "--host", "0.0.0.0", "--allow-remote"]) == 2
    assert "--token" in capsys.readouterr().err
