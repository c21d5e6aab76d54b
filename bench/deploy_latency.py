"""``python bench/deploy_latency.py``: the edge controller's control-cycle latency (read the line's
measurements, estimate, decide, write the lease, heartbeat and setpoints, write its status) over OPC-UA on
loopback, without and with 50 other clients that subscribe to every measurement and read them every period,
insecure and secured (Basic256Sha256 SignAndEncrypt), at the speed-up the issue measured (20: 250 ms per 5 s
control period, the PLC's watchdog at 750 ms).  Target: p95 under 20 % of the control period.

The 50 reading clients either hold their sessions on the PLC itself, or on the aggregating server
(``python -m jaxforge.deploy aggregate``), which holds one session on the PLC and serves them; both in one
run, so that the rows compare.  Separate processes, as on a plant (the PLC, the aggregator, the controller,
the other clients are separate programs): the twin PLC (``serve-twin``), the aggregator, the reading clients
(this script with ``--clients``), the controller (this process, an untrained policy of the default line: its
latency is the plumbing's, not the training's).  All on the one machine: the aggregator and the readers take
CPU from the PLC and the controller here, which on a plant they would not (their own box).

Prints JSON, writes bench/deploy_latency.json and its section of bench/RESULTS.md.  About 8 minutes on the
2-core CPU with the defaults.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
MARK = "<!-- bench/deploy_latency.py -->"


def free_endpoint():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"opc.tcp://127.0.0.1:{port}/jaxforge/"


async def reading_clients(endpoint: str, n: int, period: float, pki: str | None, password: str | None,
                          watchdog: float = 1.0):
    """``n`` clients, each subscribed to every measurement (publishing interval: the period) and reading them
    all every period, until killed.  ``watchdog``: asyncua's client probes the server's state every that many
    seconds and drops the connection (and reconnects) when the probe takes longer (asyncua's default 1 s)."""
    from asyncua import Client

    from jaxforge.deploy.nodes import MEASUREMENTS, NAMESPACE_URI, OBJECT
    from jaxforge.deploy.security import CLIENT_URI, ClientSecurity, Pki

    class Quiet:
        def datachange_notification(self, node, val, data):
            pass

    reads = [0]

    async def count():  # the reads done so far, every second: the parent counts them while it measures
        while True:
            await asyncio.sleep(1.0)
            print("reads", reads[0], flush=True)

    async def one(k):
        while True:
            try:
                client = Client(endpoint, timeout=10, watchdog_intervall=watchdog)
                if pki:
                    await ClientSecurity(pki=Pki(pki), user="hmi", password=password, uri=CLIENT_URI).apply(client)
                await client.connect()
                idx = await client.get_namespace_index(NAMESPACE_URI)
                obj = await client.nodes.objects.get_child(f"{idx}:{OBJECT}")
                nodes = [await obj.get_child(f"{idx}:{m}") for m in MEASUREMENTS]
                sub = await client.create_subscription(period * 1e3, Quiet())
                await sub.subscribe_data_change(nodes)
                print("ready", k, flush=True)
                while True:
                    await client.read_values(nodes)
                    reads[0] += 1
                    await asyncio.sleep(period)
            except (OSError, asyncio.TimeoutError, Exception) as err:  # noqa: BLE001 - keep reading
                print("client", k, "error", type(err).__name__, err, flush=True)
                await asyncio.sleep(1.0)

    await asyncio.gather(count(), *(one(k) for k in range(n)))


def tiny_run(root: Path, name: str = "bench", **env) -> Path:
    """The run directory ``root/name`` of an untrained policy on the default line (nominal scenario; ``env``: more
    of the experiment's env section, e.g. ``mode="production"``): the deployment's plumbing without learning."""
    from jaxforge.experiment import Experiment, describe
    from jaxforge.experiment.rundir import save_checkpoint, save_config
    from jaxforge.training import Trainer

    cfg = Experiment().replace(run=dict(name=name, runs_dir=str(root)), env=dict(scenario="nominal", **env),
                               ppo=dict(num_envs=16, num_steps=8, num_minibatches=2))
    run_dir = root / name
    run_dir.mkdir(parents=True, exist_ok=True)
    save_config(run_dir, cfg, describe(cfg))
    save_checkpoint(run_dir, Trainer(cfg).initial_state(), cfg, {"env_steps": 0})
    return run_dir


def setup_pki(root: Path) -> dict:
    """The PLC, the aggregator, the controller and the reading clients, each trusting its peers; the users
    (one file for both servers: the controller, the readers, the aggregator on the PLC)."""
    from jaxforge.deploy.security import (AGGREGATOR_URI, CLIENT_URI, CONTROLLER_URI, SERVER_URI, PasswordFile,
                                          Pki)

    apps = {"plc": (Pki(root / "plc"), SERVER_URI), "controller": (Pki(root / "controller"), CONTROLLER_URI),
            "client": (Pki(root / "client"), CLIENT_URI), "aggregator": (Pki(root / "aggregator"), AGGREGATOR_URI)}
    for name, (p, uri) in apps.items():
        p.ensure(f"bench {name}", uri)
    for name in ("controller", "client", "aggregator"):
        apps["plc"][0].trust(apps[name][0].cert, name)
        apps[name][0].trust(apps["plc"][0].cert, "plc")
    apps["aggregator"][0].trust(apps["client"][0].cert, "client")
    apps["client"][0].trust(apps["aggregator"][0].cert, "aggregator")
    users = PasswordFile(root / "users.txt")
    users.add("controller", "controller", "bench-controller")
    users.add("hmi", "operator", "bench-hmi-pass")
    users.add("aggregator", "operator", "bench-aggregator")
    (root / "aggregator.pw").write_text("bench-aggregator")
    return {k: v[0] for k, v in apps.items()} | {"users": root / "users.txt", "aggregator_pw": root / "aggregator.pw"}


def _lines(proc, seen: list, ready: threading.Event, n: int, word: str, errors: list):
    """Read a child's stdout to its end (a full pipe would block it): count the lines starting with ``word``
    (and the reading clients' errors)."""
    for line in proc.stdout:
        if line.startswith("client ") and " error " in line:
            errors.append((time.monotonic(), line.strip()))
        elif line.startswith("reads "):
            proc.reads.append((time.monotonic(), int(line.split()[1])))
        if line.startswith(word):
            seen.append(time.monotonic())
            if len(seen) >= n:
                ready.set()


def _start_reader(cmd, cwd, env, n, word, timeout):
    """A child whose stdout says when it is ready (``n`` lines starting with ``word``): (process, lines seen)
    after at most ``timeout`` s."""
    p = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    seen, ready, p.errors, p.reads = [], threading.Event(), [], []
    threading.Thread(target=_lines, args=(p, seen, ready, n, word, p.errors), daemon=True).start()
    ready.wait(timeout)
    return p, seen


def measure(run_dir: Path, pki: dict | None, n_clients: int, speedup: float, cycles: int, tmp: Path,
            via: str = "plc", reader_watchdog: float = 1.0) -> dict:
    """One row: the controller's latencies on the PLC with ``n_clients`` readers on the PLC (``via`` "plc")
    or on an aggregator in front of it ("aggregator")."""
    from jaxforge.deploy.edge import EdgeController, PolicyModel
    from jaxforge.deploy.security import ClientSecurity

    endpoint = free_endpoint()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    serve = [sys.executable, "-m", "jaxforge.deploy", "serve-twin", "--endpoint", endpoint, "--speedup", str(speedup)]
    serve += (["--pki", str(pki["plc"].folder), "--users", str(pki["users"])] if pki else ["--insecure"])
    procs = [subprocess.Popen(serve, cwd=tmp, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    connected, load, errors, reads = 0, [os.getloadavg()[0]], [], []
    try:
        time.sleep(12.0)  # the PLC compiles its step and starts its server
        readers = endpoint
        if via == "aggregator":
            readers = free_endpoint()
            agg = [sys.executable, "-m", "jaxforge.deploy", "aggregate", "--upstream", endpoint, "--endpoint", readers]
            agg += (["--pki", str(pki["aggregator"].folder), "--users", str(pki["users"]), "--password-file",
                     str(pki["aggregator_pw"])] if pki else ["--insecure"])
            p, seen = _start_reader(agg, tmp, env, 1, "aggregating", 90)
            procs.append(p)
            if not seen:
                raise RuntimeError("the aggregator did not open its endpoint within 90 s")
        if n_clients:
            cl = [sys.executable, __file__, "--clients", str(n_clients), "--endpoint", readers,
                  "--period", str(5.0 / speedup), "--reader-watchdog", str(reader_watchdog)]
            cl += ["--client-pki", str(pki["client"].folder), "--client-password", "bench-hmi-pass"] if pki else []
            p, seen = _start_reader(cl, tmp, env, n_clients, "ready", 120)
            procs.append(p)
            errors, reads = p.errors, p.reads
            connected = len(seen)
            if connected < n_clients:  # measured anyway (the others go on trying): the row says how many
                print(f"only {connected} of {n_clients} reading clients connected within 120 s", file=sys.stderr)
        security = (ClientSecurity(pki=pki["controller"], user="controller", password="bench-controller")
                    if pki else None)
        ctl = EdgeController(PolicyModel.load(run_dir), endpoint=endpoint, request_timeout=5.0, security=security,
                             record=tmp / f"record-{n_clients}-{bool(pki)}-{via}.sqlite")

        async def run():
            task = asyncio.create_task(ctl.run())
            while len(ctl.latencies_ms) < cycles + 5 and not task.done():
                await asyncio.sleep(0.1)
            ctl.stop()
            await asyncio.wait_for(task, 30)

        t0 = time.monotonic()
        asyncio.run(run())
        t1 = time.monotonic()
        load.append(os.getloadavg()[0])
    finally:
        for p in procs[::-1]:  # the readers first: a reader of a killed server has an error, not a finding
            p.kill()
            p.wait()
    errors = [line for t, line in errors if t0 <= t <= t1]  # while the controller was measured
    window = [(t, c) for t, c in reads if t0 <= t <= t1]
    rate = (window[-1][1] - window[0][1]) / (window[-1][0] - window[0][0]) if len(window) > 1 else 0.0
    lat = np.asarray(ctl.latencies_ms[5:])  # after the first cycles (the connection settling)
    period_ms = 5.0 / speedup * 1e3
    return {"security": "Basic256Sha256 SignAndEncrypt" if pki else "none (--insecure)", "clients": n_clients,
            "clients_on": via if n_clients else "-", "clients_connected": connected,
            "reader_watchdog_s": reader_watchdog, "speedup": speedup, "period_ms": period_ms, "cycles": int(lat.size),
            "median_ms": float(np.median(lat)), "p95_ms": float(np.percentile(lat, 95)), "max_ms": float(lat.max()),
            "p95_fraction_of_period": float(np.percentile(lat, 95) / period_ms),
            "faults": len(ctl.events), "reader_errors": len(errors), "reader_reads_per_s": round(rate, 1),
            "reader_error_kinds": sorted({" ".join(e.split()[3:5])[:80] for e in errors}),
            "load_1min": [round(x, 2) for x in load]}


def write_section(results: dict, path: Path) -> None:
    m = results["machine"]
    lines = [MARK, f"## OPC-UA control-cycle latency (`python bench/deploy_latency.py`, {m['cpu']}, {m['cores']} "
             f"cores, {m['date']})", "",
             "The edge controller's cycle (read, estimate, decide, write lease + heartbeat + setpoints, write its "
             "status) on loopback; the PLC, the aggregator, the controller and the reading clients in separate "
             "processes on the one machine (shared with other jobs: the 1-minute load average before and after "
             "each row is in the last column); faults: the controller's events; reader errors: failed reads or "
             "connections of the reading clients while the controller was measured; reads/s: the reading clients' "
             "completed reads per second then (50 clients keeping up: 200); each reading client subscribes to "
             "every measurement and reads them all every period, on the PLC itself or on the aggregating server "
             "(`python -m jaxforge.deploy aggregate`: one session on the PLC). Target: p95 under 20 % of the "
             "control period.", "",
             "| security | reading clients (connected) | on | speed-up (period) | cycles | median (ms) | p95 (ms) | "
             "max (ms) | p95 / period | faults | reader errors | reads/s | load |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results["rows"]:
        lines.append(f"| {r['security']} | {r['clients']} ({r['clients_connected']}) | {r['clients_on']} | "
                     f"{r['speedup']:g} ({r['period_ms']:.0f} ms) | {r['cycles']} | {r['median_ms']:.1f} | "
                     f"{r['p95_ms']:.1f} | {r['max_ms']:.1f} | {100 * r['p95_fraction_of_period']:.1f} % | "
                     f"{r['faults']} | {r.get('reader_errors', 0)} | {r.get('reader_reads_per_s', 0):.0f} | "
                     f"{' -> '.join(f'{x:.1f}' for x in r['load_1min'])} |")
    lines += [MARK, ""]
    from throughput import replace_section

    replace_section(path, MARK, lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--speedup", type=float, default=20.0)
    ap.add_argument("--cycles", type=int, default=100, help="cycles measured per row")
    ap.add_argument("--n-clients", type=int, default=50)
    ap.add_argument("--via", nargs="+", choices=("plc", "aggregator"), default=["plc", "aggregator"],
                    help="where the reading clients connect: the PLC, the aggregator, or both (rows of each)")
    ap.add_argument("--out", default=str(Path(__file__).with_name("deploy_latency.json")))
    ap.add_argument("--results", default=str(Path(__file__).with_name("RESULTS.md")))
    ap.add_argument("--reader-watchdog", type=float, default=1.0, metavar="S",
                    help="the reading clients' connection watchdog: a server state probe every S s that must answer "
                         "within S s, else the client reconnects (default 1: asyncua's)")
    ap.add_argument("--clients", type=int, default=0, help=argparse.SUPPRESS)  # the reading clients' process
    ap.add_argument("--endpoint", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--period", type=float, default=0.25, help=argparse.SUPPRESS)
    ap.add_argument("--client-pki", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--client-password", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.clients:
        asyncio.run(reading_clients(args.endpoint, args.clients, args.period, args.client_pki, args.client_password,
                                    args.reader_watchdog))
        return
    import logging

    logging.basicConfig(level=logging.ERROR)
    logging.getLogger("jaxforge.deploy.edge").setLevel(logging.WARNING)  # the controller's faults, if any
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from throughput import machine

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        run_dir, pki = tiny_run(tmp / "runs"), setup_pki(tmp / "pki")
        rows = []
        for secure in (False, True):
            for n, via in ((0, "plc"), (args.n_clients, "plc"), (args.n_clients, "aggregator")):
                if via not in args.via:
                    continue
                rows.append(measure(run_dir, pki if secure else None, n, args.speedup, args.cycles, tmp, via,
                                    args.reader_watchdog))
                print(json.dumps(rows[-1]), flush=True)
    results = {"machine": machine(), "rows": rows}
    Path(args.out).write_text(json.dumps(results, indent=2))
    write_section(results, Path(args.results))
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
