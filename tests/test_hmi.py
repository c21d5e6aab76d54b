"""The operator screen (``python -m jaxforge.deploy hmi``, docs/deployment.md "The operator screen"): the page in
a real headless browser (Debian's Chromium through Selenium) against ``serve-twin --insecure`` on a line that is
not the default one; the PLC reader over a secured endpoint with the operator role, through a server restart;
the record reader and who is in charge; bad arguments.  Needs the deploy extra (asyncua, aiohttp)."""

import asyncio
import importlib.util
import io
import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("asyncua")
pytest.importorskip("aiohttp")

from jaxforge.deploy.cli import main  # noqa: E402
from jaxforge.deploy.edge import log_fields  # noqa: E402
from jaxforge.deploy.hmi import Hmi, PlcReader, RecordReader, in_charge, line_layout  # noqa: E402
from jaxforge.deploy.record import Record  # noqa: E402
from jaxforge.deploy.security import HMI_URI, SERVER_URI, ClientSecurity, PasswordFile, Pki, ServerSecurity  # noqa
from jaxforge.twin import load_line, resolve_line  # noqa: E402

ROOT = Path(__file__).parents[1]
FOUR_ZONES = Path(__file__).parent / "data" / "lines" / "four_zones.toml"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
NO_BROWSER = ("no headless browser here: the test needs Debian's chromium and chromium-driver (apt-get install "
              "chromium chromium-driver; .ci/run does it) and selenium (pip install -e '.[test]')")
needs_browser = pytest.mark.skipif(not (CHROMIUM and CHROMEDRIVER and importlib.util.find_spec("selenium")),
                                   reason=NO_BROWSER)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def measurements(plant, t, bar, head):
    """One cycle's measurements as the controller reads them (what the record's line columns take)."""
    n = plant.n_pyrometers
    return {"SimTime": t, "BarNumber": bar, "Mode": "normal", "HeadPosition": head,
            "ZonePower": list(plant.recipe_power), "PyrometerTemperature": list(np.linspace(400.0, 1070.0, n)),
            "Cycle": int(t / 5)}


def write_cycle(record, plant, t, bar, model="normal-0", status="ok", shielded=0, filtered=0):
    extra = {"wall_time": f"{time.time():.3f}", "cycle": int(t / 5), "model": model, "status": status,
             "shielded": shielded, "filtered": filtered, "latency_ms": "3.0"}
    assert record.row(measurements(plant, t, bar, head=2.0 + (0.04 * t) % plant.line_length), **extra)


def a_record(path, plant, bars=2, pieces=None):
    """A record as the edge controller writes it (through the same class): cycles of ``bars`` bars, the pieces
    of every finished one, which run is DRL_n and DRL_wh, and a shield intervention every third cycle."""
    record = Record(path, plant, log_fields(plant))
    record.set_meta("controller", json.dumps({"normal": "normal-0", "hold": "warm-hold-0", "id": "edge:1",
                                              "shadow": False}))
    n = pieces or 10
    t = 0.0
    for bar in range(bars + 1):
        if bar > 0:  # the finished bar's pieces go in with the first cycle of the next
            record.pieces(bar - 1, np.linspace(1050.0, 1085.0, n) + bar)
        for k in range(6):
            t += 5.0
            write_cycle(record, plant, t, bar, shielded=int(k % 3 == 0), filtered=int(k == 4))
    return record, t


# ------------------------------------------------------------------------------------------- the browser
@needs_browser
def test_the_page_in_a_headless_browser_draws_the_line_file_and_follows_the_plc(tmp_path):
    """serve-twin --insecure of the four-zone line at speed-up 50, a stand-in controller (lease, heartbeat,
    setpoints, a record row per cycle), the hmi with its record, the page in headless Chromium: the drawing has
    the line file's zones, coils and pyrometers (not the default line's), its pixels are not blank, the values
    change between two reads, the setpoints written and the record's model, interventions and pieces are shown,
    no script error; when the PLC goes away the page says so."""
    from PIL import Image
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    plant = load_line(FOUR_ZONES)
    opc, http = free_port(), free_port()
    endpoint = f"opc.tcp://127.0.0.1:{opc}/jaxforge/"
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    db = tmp_path / "record.sqlite"
    stop_writer, ready = threading.Event(), threading.Event()
    written = [0.123e6 + 0.01e6 * k for k in range(len(plant.controlled_zones))]  # W, what the page must show

    async def controller():
        """What an edge controller does each cycle, without its models: the lease, a heartbeat and the setpoints
        written to the PLC, a row in its record (its own thread: sqlite's objects stay in one)."""
        from asyncua import Client

        from jaxforge.deploy.nodes import NAMESPACE_URI, OBJECT, setpoint_names

        record, t = a_record(db, plant, bars=2, pieces=12)
        ready.set()
        heartbeat = 0
        try:
            while not stop_writer.is_set():
                try:
                    async with Client(endpoint, timeout=2) as client:
                        idx = await client.get_namespace_index(NAMESPACE_URI)
                        obj = await client.nodes.objects.get_child(f"{idx}:{OBJECT}")
                        nodes = [await obj.get_child(f"{idx}:{n}") for n in
                                 ("ControllerId", "ControllerHeartbeat", *setpoint_names(plant.controlled_zones))]
                        while not stop_writer.is_set():  # heartbeats well inside the PLC's 3 periods (0.3 s)
                            heartbeat += 1
                            await client.write_values(nodes, ["edge:1", heartbeat, *written])
                            if heartbeat % 5 == 0:  # a row every 0.5 s: the record stays fresh
                                t += 5.0
                                write_cycle(record, plant, t, 2, model="normal-0", shielded=0)
                            await asyncio.sleep(0.1)
                except Exception:  # noqa: BLE001 - not up yet, gone, or refused: the same here
                    await asyncio.sleep(0.5)  # the PLC is not up yet (or has gone): try again
        finally:
            record.close()

    logs = {name: open(tmp_path / f"{name}.log", "w") for name in ("plc", "hmi")}
    plc = subprocess.Popen([sys.executable, "-m", "jaxforge.deploy", "serve-twin", "--insecure", "--speedup", "50",
                            "--line", str(FOUR_ZONES), "--endpoint", endpoint], cwd=ROOT, env=env,
                           stdout=logs["plc"], stderr=subprocess.STDOUT)
    hmi = subprocess.Popen([sys.executable, "-m", "jaxforge.deploy", "hmi", "--insecure", "--endpoint", endpoint,
                            "--line", str(FOUR_ZONES), "--http", f"127.0.0.1:{http}", "--record", str(db),
                            "--refresh", "0.25", "--bars", "2"], cwd=ROOT, env=env,
                           stdout=logs["hmi"], stderr=subprocess.STDOUT)
    thread = threading.Thread(target=lambda: asyncio.run(controller()), daemon=True)
    thread.start()
    assert ready.wait(30)
    driver = None
    try:
        deadline = time.monotonic() + 90
        state = None
        while time.monotonic() < deadline:  # the PLC compiles its twin first (about 10 s on 2 cores)
            assert plc.poll() is None and hmi.poll() is None, (tmp_path / "plc.log").read_text()[-2000:] + (
                tmp_path / "hmi.log").read_text()[-2000:]
            try:
                state = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{http}/api/state", timeout=2).read())
                if state["plc"]["state"] == "connected":
                    break
            except OSError:
                pass
            time.sleep(0.5)
        assert state is not None and state["plc"]["state"] == "connected", state

        options = webdriver.ChromeOptions()
        options.binary_location = CHROMIUM
        for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                    "--window-size=1280,1300"):
            options.add_argument(arg)
        options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
        driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
        driver.get(f"http://127.0.0.1:{http}/")
        wait = WebDriverWait(driver, 20)
        wait.until(lambda d: d.find_element(By.ID, "plc-state").text == "connected")
        wait.until(lambda d: d.find_element(By.ID, "charge").text != "-")
        count = lambda css: len(driver.find_elements(By.CSS_SELECTOR, css))  # noqa: E731
        assert count("#line g.zone") == plant.n_zones == 4
        assert count("#line rect.coil") == plant.n_coils == 12
        assert count("#line g.pyrometer") == plant.n_pyrometers
        # The table is re-rendered with every update: read it again if a row is replaced while it is read.
        names = [z.name + (" *" if z.controlled else "") for z in plant.zones]
        from selenium.common.exceptions import StaleElementReferenceException
        WebDriverWait(driver, 20, ignored_exceptions=(StaleElementReferenceException,)).until(
            lambda d: [e.text for e in d.find_elements(By.CSS_SELECTOR, "#zones tr.zone-row td:first-child")] == names)
        # Live: two reads a second and a half apart differ (cycle, line time), the bar is drawn in the line.
        first = [driver.find_element(By.ID, i).text for i in ("cycle", "sim-time")]
        drawn = count("#bars rect.segment")
        time.sleep(1.5)
        second = [driver.find_element(By.ID, i).text for i in ("cycle", "sim-time")]
        assert first[0] != "-" and int(second[0]) > int(first[0]) and first[1] != second[1], (first, second)
        assert drawn + count("#bars rect.segment") > 0
        # What only the record knows: the model in charge, the interventions, the pieces of the last 2 bars.
        wait.until(lambda d: d.find_element(By.ID, "charge").text == "DRL_n")
        zones = driver.find_element(By.ID, "zones").text
        assert all(f"{w / 1e6:.3f}" in zones for w in written), zones
        assert "edge:1" in driver.find_element(By.ID, "charge-detail").text
        assert "cycles" in driver.find_element(By.ID, "record-state").text
        assert count("#pieces circle.piece") == 2 * 12
        assert "shield in" in driver.find_element(By.ID, "interventions").text
        assert "safety filter in 3" in driver.find_element(By.ID, "interventions").text
        # The screenshot: the line's drawing is there (many colours inside its box, not a blank rectangle).
        png = driver.get_screenshot_as_png()
        (tmp_path / "hmi.png").write_bytes(png)
        if os.environ.get("JAXFORGE_HMI_SCREENSHOT"):
            Path(os.environ["JAXFORGE_HMI_SCREENSHOT"]).write_bytes(png)
        ratio = driver.execute_script("return window.devicePixelRatio") or 1
        box = driver.find_element(By.ID, "line").rect
        image = Image.open(io.BytesIO(png)).convert("RGB")
        crop = image.crop(tuple(int(round(v * ratio)) for v in (box["x"], box["y"], box["x"] + box["width"],
                                                                 box["y"] + box["height"])))
        pixels = np.asarray(crop).reshape(-1, 3)
        assert len({tuple(p) for p in pixels[::7]}) > 30 and pixels.std() > 10
        errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        assert not errors, errors
        # The PLC goes away: the page says disconnected (and keeps trying).
        plc.terminate()
        plc.wait(timeout=20)
        wait.until(lambda d: d.find_element(By.ID, "plc-state").text == "disconnected")
        assert driver.find_element(By.ID, "disconnected").is_displayed()
        assert driver.find_element(By.ID, "charge").text == "unknown"
    finally:
        stop_writer.set()
        thread.join(timeout=5)
        if driver is not None:
            driver.quit()
        for proc in (plc, hmi):
            if proc.poll() is None:
                proc.terminate()
                proc.wait(timeout=20)
        for fh in logs.values():
            fh.close()


# ------------------------------------------------------------------------------- the PLC, secured
def test_the_reader_is_an_operator_on_the_secured_plc_and_reconnects_after_a_restart(tmp_path):
    """Default security: the HMI's own certificate folder (trusted by the PLC and trusting it), an operator user.
    It reads the line, writes nothing (no intrusion counted), says "disconnected" while the server is down and
    reconnects by itself when it is back; a wrong password is refused (and counted by the PLC)."""
    from jaxforge.deploy.plc import TwinPLC
    from jaxforge.experiment import Experiment, build_env

    apps = {name: Pki(tmp_path / name) for name in ("plc", "hmi")}
    apps["plc"].ensure("jaxforge plc", SERVER_URI)
    apps["hmi"].ensure("jaxforge hmi", HMI_URI)
    apps["plc"].trust(apps["hmi"].cert, "hmi")
    apps["hmi"].trust(apps["plc"].cert, "plc")
    users = PasswordFile(tmp_path / "users.txt")
    users.add("hmi", "operator", "hmi-secret-1")
    cfg = Experiment().replace(line=dict(segments=10), env=dict(scenario="nominal"))
    env, params = build_env(cfg, "nominal", safety_filter="off")
    endpoint = f"opc.tcp://127.0.0.1:{free_port()}/jaxforge/"
    plc = TwinPLC(env, params, endpoint=endpoint, speedup=50.0, seed=0,
                  security=ServerSecurity(pki=apps["plc"], users=users))
    plant = env.config.plant
    reader = PlcReader(plant, endpoint, ClientSecurity(pki=apps["hmi"], user="hmi", password="hmi-secret-1",
                                                       uri=HMI_URI), refresh=0.1, max_backoff=0.5)
    wrong = PlcReader(plant, endpoint, ClientSecurity(pki=apps["hmi"], user="hmi", password="wrong-password",
                                                      uri=HMI_URI), refresh=0.1, max_backoff=0.5)
    hmi = Hmi(plant, reader)

    async def until(check, timeout=20.0):
        deadline = time.monotonic() + timeout
        while not check():
            assert time.monotonic() < deadline, (reader.snapshot(), wrong.snapshot(), plc.intrusions[-5:])
            await asyncio.sleep(0.05)

    async def body():
        await plc.start_server()
        line = asyncio.create_task(plc.run())
        stop = asyncio.Event()
        polls = [asyncio.create_task(reader.run(stop)), asyncio.create_task(wrong.run(stop))]
        try:
            await until(lambda: reader.state == "connected" and "Cycle" in reader.values)
            c0 = reader.values["Cycle"]
            await until(lambda: reader.values["Cycle"] > c0)
            snap = hmi.snapshot()
            assert snap["plc"]["state"] == "connected" and len(snap["plc"]["values"]["PyrometerTemperature"]) == \
                plant.n_pyrometers
            assert snap["in_charge"]["who"] in ("none", "recipe fallback")  # no controller on this line
            json.dumps(snap, allow_nan=False)  # strict JSON (the exit temperatures are NaN before a bar)
            # The wrong password: refused by the PLC (counted as an intrusion), never connected.
            await until(lambda: any("login refused for user 'hmi'" in t for _, t in plc.intrusions))
            assert wrong.state == "disconnected" and wrong.connections == 0, wrong.snapshot()
            await plc.stop_server()
            await until(lambda: reader.state == "disconnected")
            assert reader.snapshot()["values"] == {} and in_charge(reader.snapshot(), None)["who"] == "unknown"
            await plc.start_server()
            await until(lambda: reader.state == "connected" and reader.connections == 2, timeout=30)
            c1 = reader.values["Cycle"]
            await until(lambda: reader.values["Cycle"] > c1)
            stop.set()
            await asyncio.gather(*polls)
            # The operator wrote and asked for nothing it may not: no intrusion but the wrong password's logins.
            assert not [text for _, text in plc.intrusions if "login refused" not in text], plc.intrusions
            assert plc.setpoint_writes == 0
        finally:
            stop.set()
            line.cancel()
            await plc.stop_server()

    asyncio.run(body())


def test_the_line_runs_on_when_its_server_stops_in_the_middle_of_a_publish():
    """A server stopped while a period's values are being written (the reconnect test above, under load) must not
    end the line: the publish stops quietly and the next server gets everything."""
    import random

    from jaxforge.deploy.plc import TwinPLC
    from jaxforge.experiment import Experiment, build_env

    cfg = Experiment().replace(line=dict(segments=10), env=dict(scenario="nominal"))
    env, params = build_env(cfg, "nominal", safety_filter="off")
    plc = TwinPLC(env, params, endpoint=f"opc.tcp://127.0.0.1:{free_port()}/jaxforge/", speedup=1000.0, seed=0,
                  security=ServerSecurity(insecure=True))
    rng = random.Random(0)

    async def body():
        await plc.start_server()
        line = asyncio.create_task(plc.run())
        try:
            for _ in range(4):  # stops at random moments of the 5 ms periods
                await asyncio.sleep(rng.uniform(0.0, 0.02))
                await plc.stop_server()
                await asyncio.sleep(rng.uniform(0.0, 0.01))
                await plc.start_server()
            c0 = plc.cycle
            await asyncio.sleep(0.3)
            assert not line.done(), line.exception() if line.done() else None
            assert plc.cycle > c0 and plc.server is not None
        finally:
            line.cancel()
            await plc.stop_server()

    asyncio.run(body())


# --------------------------------------------------------------------------------------- the record
def test_the_record_reader_and_who_is_in_charge(tmp_path):
    plant = resolve_line("default")
    db = tmp_path / "record.sqlite"
    reader = RecordReader(db, bars=2)
    assert reader.read()["state"] == "absent"
    record, t = a_record(db, plant, bars=3)
    out = reader.read()  # read-only while the writer holds the record
    assert out["state"] == "ok" and out["counts"]["cycles"] == 24 and [b["bar"] for b in out["pieces"]] == [1, 2]
    assert out["interventions"]["shield_cycles"] == 8 and out["interventions"]["window"] == 24
    assert out["interventions"]["filter_cycles"] == 4  # the safety filter's column (edge.log_fields "filtered")
    assert out["controller"]["hold"] == "warm-hold-0"
    plc = {"state": "connected", "values": {"ControlPeriod": 5.0, "Speedup": 50.0, "ControllerId": "edge:1",
                                            "AlarmWatchdog": False}}
    assert in_charge(plc, out)["who"] == "DRL_n"
    write_cycle(record, plant, t + 5, 3, model="warm-hold-0")
    assert in_charge(plc, reader.read())["who"] == "DRL_wh"
    write_cycle(record, plant, t + 10, 3, model="mpc(normal-0)")
    assert in_charge(plc, reader.read())["who"] == "MPC"
    write_cycle(record, plant, t + 15, 3, status="shadow")
    assert in_charge(plc, reader.read())["who"] == "shadow"
    write_cycle(record, plant, t + 20, 3, status="lease refused (BadLocked): nothing written")
    assert in_charge(plc, reader.read())["who"] == "standby"
    record.event(None, "stale data: no new cycle for 3 control periods; wrote the recipe powers 2e5 2e5 2e5 W")
    assert in_charge(plc, reader.read())["who"] == "recipe fallback"
    assert in_charge({**plc, "values": {**plc["values"], "AlarmWatchdog": True}}, out)["who"] == "recipe fallback"
    assert in_charge(plc, out, now=time.time() + 60)["who"] == "controller"  # a record gone quiet says nothing
    assert in_charge({"state": "disconnected", "values": {}}, out)["who"] == "unknown"
    record.close()
    (tmp_path / "not-a-record.sqlite").write_text("hello")
    assert RecordReader(tmp_path / "not-a-record.sqlite").read()["state"] == "error"
    # The drawing is the line file's: zones, coils at their positions, pyrometers, limits.
    for line in (plant, load_line(FOUR_ZONES)):
        layout = line_layout(line)
        start, end = line.coil_positions()
        assert [len(z["coils"]) for z in layout["zones"]] == [z.coils for z in line.zones]
        np.testing.assert_allclose([c for z in layout["zones"] for c in z["coils"]], np.stack([start, end], 1))
        assert len(layout["pyrometers"]) == line.n_pyrometers
        assert layout["limits"]["desired_c"] == [line.spec.desired_low, line.spec.desired_high]


def test_bad_arguments_are_refused_naming_the_flag(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("JAXFORGE_OPCUA_PASSWORD", raising=False)
    (tmp_path / "text.sqlite").write_text("not a database")
    cases = [(["--http", "8080"], "--http"), (["--http", "127.0.0.1:http"], "--http PORT"),
             (["--http", "127.0.0.1:70000"], "--http PORT"), (["--refresh", "0"], "--refresh"),
             (["--bars", "0"], "--bars"), (["--endpoint", "http://plc:4840/"], "--endpoint"),
             (["--record", str(tmp_path / "text.sqlite")], "--record"),
             (["--line", str(tmp_path / "missing.toml")], "missing.toml")]
    for args, flag in cases:
        assert main(["hmi", "--insecure", *args]) == 2, args
        assert flag in capsys.readouterr().err, args
    assert main(["hmi", "--pki", str(tmp_path / "pki")]) == 2  # default security needs the operator's password
    assert "--password-file" in capsys.readouterr().err
    port = free_port()
    with socket.socket() as busy:  # a port taken: the error names --http, nothing is left running
        busy.bind(("127.0.0.1", port))
        busy.listen()
        assert main(["hmi", "--insecure", "--http", f"127.0.0.1:{port}"]) == 2
        assert "--http" in capsys.readouterr().err
