"""``python -m jaxforge.deploy {serve-twin, control, hmi, aggregate, plot, certs, user}``: the twin as an OPC-UA PLC,
the edge controller that drives a line (or the twin) with trained policies, the operator screen, the aggregating
server the readers connect to instead of the PLC, plots of its log, and the endpoint's certificates and users."""

from __future__ import annotations

import argparse
import asyncio
import csv
import json
import getpass
import logging
import os
import sys
from pathlib import Path

import numpy as np

from jaxforge.deploy.nodes import DEFAULT_ENDPOINT, SetupError
from jaxforge.deploy.record import RecordLocked


PKI_DEFAULT = {"plc": Path("pki/plc"), "controller": Path("pki/controller"), "hmi": Path("pki/hmi"),
               "client": Path("pki/client"), "aggregator": Path("pki/aggregator")}
AGGREGATOR_ENDPOINT = "opc.tcp://127.0.0.1:4841/jaxforge/"
USERS_DEFAULT = Path("pki/users.txt")
PASSWORD_ENV = "JAXFORGE_OPCUA_PASSWORD"
INSECURE_WARNING = ("WARNING: --insecure: SecurityPolicy None, no certificates, anonymous clients. Anyone who can "
                    "reach the endpoint can read the line and (without --insecure's lease holder) fight for it. "
                    "A local demo only, never on a plant network.")


def _security_args(parser, app: str):
    g = parser.add_argument_group("security (default: Basic256Sha256 / Aes256Sha256RsaPss, SignAndEncrypt)")
    g.add_argument("--pki", type=Path, default=PKI_DEFAULT[app], metavar="DIR",
                   help=f"certificate folder: own/ (made on first start), trusted/ (the peers accepted), rejected/ "
                        f"(default {PKI_DEFAULT[app]})")
    g.add_argument("--insecure", action="store_true",
                   help="SecurityPolicy None and anonymous clients: a local demo only (a warning is printed)")
    return g


def build_parser():
    p = argparse.ArgumentParser(prog="python -m jaxforge.deploy", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("serve-twin", help="run the twin behind an OPC-UA server (the line's PLC)")
    s.add_argument("--endpoint", default=DEFAULT_ENDPOINT, help=f"OPC-UA endpoint (default {DEFAULT_ENDPOINT})")
    g = _security_args(s, "plc")
    g.add_argument("--users", type=Path, default=USERS_DEFAULT, metavar="FILE",
                   help=f"password file (python -m jaxforge.deploy user add; default {USERS_DEFAULT})")
    g.add_argument("--host", action="append", default=[], metavar="NAME",
                   help="a host name or address the PLC is reached at, for its certificate (repeatable)")
    s.add_argument("--speedup", type=float, default=1.0, help="line seconds per wall second (default 1: real time)")
    s.add_argument("--mode", choices=("normal", "warm-hold", "production"), default="normal",
                   help="'warm-hold': every bar goes through a downstream stop and warm hold; 'production': bars end "
                        "to end, with stops nobody announces (--stops)")
    s.add_argument("--stops", choices=("on", "off"), default="on",
                   help="with --mode production: stops of any length at any moment, drawn from the line file's "
                        "[production] (default on)")
    s.add_argument("--scenario", default="train", help="distribution the bars are drawn from (default train)")
    s.add_argument("--line", default="default", metavar="FILE",
                   help="line description file of the line the twin plays (default: the shipped line)")
    s.add_argument("--seed", type=int, default=0, help="seed of the bar draws")
    s.add_argument("--bars", type=int, default=None, help="stop after this many bars (default: run until Ctrl-C)")
    s.add_argument("--retain", type=Path, default=None, metavar="FILE",
                   help="the PLC's retentive memory (SQLite): cycle count, line time and every finished bar survive "
                        "a restart on the same file (default: none, a restart starts the line afresh)")
    s.add_argument("--recipe", type=float, nargs="+", default=None, metavar="MW",
                   help="recipe powers (MW), one per controlled zone, the PLC runs at start and when its watchdog "
                        "trips (default: the line file's production_power_mw)")
    t = s.add_argument_group("a test plant that is not the controller's twin (all off by default)")
    t.add_argument("--plant", default=None, metavar="FILE",
                   help="line description whose physics the twin plays underneath --line (same layout; e.g. "
                        "jaxforge/data/lines/mismatched.toml: 4 %% lower efficiency above Curie, in-coil emissivity "
                        "0.15, 2 mm more diameter, axial conduction)")
    t.add_argument("--pyrometer-noise", type=float, default=0.0, metavar="K", help="white noise (standard deviation)")
    t.add_argument("--pyrometer-bias", type=float, default=0.0, metavar="K",
                   help="one pyrometer per zone (drawn per bar) off by +-K")
    t.add_argument("--pyrometer-dropout", type=float, default=0.0, metavar="P",
                   help="probability that a reading is NaN")
    t.add_argument("--pyrometer-stuck", type=float, default=0.0, metavar="P",
                   help="probability per cycle that a pyrometer freezes at its last reading (6 cycles on average)")
    t.add_argument("--scale", type=float, default=0.0, metavar="FRACTION",
                   help="fraction of the bar surface with scale (emissivity 15 %% below the pyrometers' setting: "
                        "they read low there)")
    t.add_argument("--soft-sensor", action="store_true",
                   help="also publish the twin's own segment temperatures (SegmentTemperature, SegmentOnLine), as "
                        "the paper's demonstration does; a real line has no such nodes")
    t.add_argument("--drift", default=None, metavar="ZONE:FRACTION:ONSET_S:RAMP_S",
                   help="a plant that drifts from the twin: zone ZONE's efficiency above the Curie point changes by "
                        "FRACTION of its value (in (-0.5, 0.5)), from ONSET_S s of line time on, linearly over "
                        "RAMP_S s (0: a step); e.g. 2:-0.10:600:3600")
    c = sub.add_parser("control", help="drive the line's OPC-UA server with trained policies")
    c.add_argument("run_dir", type=Path, help="DRL_n run directory (train.py)")
    c.add_argument("--hold-run", type=Path, default=None, help="DRL_wh run directory, used from a warm hold on")
    c.add_argument("--controller", choices=("policy", "mpc"), default="policy",
                   help="'policy': the run's trained policy (default); 'mpc': the receding-horizon controller "
                        "(jaxforge/control/mpc.py) on the run's twin and estimator, warm hold included")
    c.add_argument("--mpc-horizon", type=int, default=None, metavar="PERIODS",
                   help="the MPC's horizon in control periods (default: MpcConfig's, 12)")
    c.add_argument("--mpc-iterations", type=int, default=None, metavar="N",
                   help="the MPC's projected Adam steps per period (default: MpcConfig's, 5)")
    c.add_argument("--mpc-members", type=int, default=None, metavar="N",
                   help="parameter draws of the robust MPC (default 1: the nominal twin)")
    c.add_argument("--safety-filter", choices=("on", "off"), default="on",
                   help="the env's predictive safety filter on every cycle's setpoints, after the shield (default "
                        "on; a pyrometer policy has no segment temperatures to predict from and runs without)")
    c.add_argument("--endpoint", default=DEFAULT_ENDPOINT, help=f"OPC-UA endpoint (default {DEFAULT_ENDPOINT})")
    g = _security_args(c, "controller")
    g.add_argument("--user", default="controller", help="user name on the PLC (role controller; default controller)")
    g.add_argument("--password-file", type=Path, default=None, metavar="FILE",
                   help=f"file holding the password (default: the environment variable {PASSWORD_ENV})")
    g.add_argument("--policy", choices=("Basic256Sha256", "Aes256Sha256RsaPss"), default="Basic256Sha256",
                   help="security policy, SignAndEncrypt (default Basic256Sha256)")
    g.add_argument("--controller-id", default=None,
                   help="this controller's id in the lease (ControllerId; default HOST:PID)")
    c.add_argument("--record", type=Path, default=None, metavar="DB",
                   help="the record: cycles, pieces, events in SQLite (WAL, one transaction per cycle, continued "
                        "after a restart, one controller at a time; default deploy/record.sqlite unless --log); "
                        "python -m jaxforge.deploy export DB --out FILE.csv for the line log")
    c.add_argument("--log", type=Path, default=None, metavar="CSV",
                   help="instead of the record: the line log as CSV files directly (FILE, FILE.pieces.csv, "
                        "FILE.events.csv; not safe against a crash mid-row)")
    c.add_argument("--bars", type=int, default=None, help="stop after this many finished bars (default: never)")
    c.add_argument("--recipe", type=float, nargs="+", default=None, metavar="MW",
                   help="fallback recipe powers (MW), one per controlled zone, for stale data (default: the line "
                        "file's production_power_mw)")
    c.add_argument("--line", default=None, metavar="FILE",
                   help="line description file of the line to drive; must have the layout the run was trained "
                        "for (default: the run's own line)")
    c.add_argument("--stale-periods", type=float, default=3.0, help="control periods without data before the fallback")
    c.add_argument("--shadow", action="store_true",
                   help="shadow mode: compute and log what would be written, beside the line's own setpoints, and "
                        "write nothing (to build trust before handing over)")
    c.add_argument("--soft-sensor", action="store_true",
                   help="read the twin PLC's own segment temperatures (serve-twin --soft-sensor) instead of "
                        "estimating them from the pyrometers (the paper's demonstration only)")
    c.add_argument("--drift-thresholds", type=Path, default=None, metavar="JSON",
                   help="the drift detector's thresholds (bench/drift.py's output, or its 'thresholds' entry alone; "
                        "default: the shipped ones of the default line)")
    h = sub.add_parser("hmi", help="the operator screen: a web page of the line (read only)")
    h.add_argument("--endpoint", default=DEFAULT_ENDPOINT,
                   help=f"the PLC's OPC-UA endpoint (default {DEFAULT_ENDPOINT})")
    g = _security_args(h, "hmi")
    g.add_argument("--user", default="hmi", help="user name on the PLC (role operator; default hmi)")
    g.add_argument("--password-file", type=Path, default=None, metavar="FILE",
                   help=f"file holding the password (default: the environment variable {PASSWORD_ENV})")
    g.add_argument("--policy", choices=("Basic256Sha256", "Aes256Sha256RsaPss"), default="Basic256Sha256",
                   help="security policy, SignAndEncrypt (default Basic256Sha256)")
    h.add_argument("--http", default=None, metavar="HOST:PORT",
                   help="where the page is served (default 127.0.0.1:8480: this box only; another address "
                        "shows the line to anyone who reaches it)")
    h.add_argument("--record", type=Path, default=None, metavar="DB",
                   help="the controller's record (control --record), read only: the model in charge, the "
                        "shield's interventions, events, the pieces of the last bars (default: none)")
    h.add_argument("--line", default="default", metavar="FILE",
                   help="line description file of the line the PLC runs: what is drawn (default: the shipped line)")
    h.add_argument("--refresh", type=float, default=0.5, metavar="S", help="seconds between reads (default 0.5)")
    h.add_argument("--bars", type=int, default=3, metavar="N",
                   help="finished bars whose pieces are shown (default 3)")
    a = sub.add_parser("aggregate", help="an aggregating server: one read-only session on the PLC, its address "
                                         "space served to the readers (HMIs, historians, dashboards)")
    a.add_argument("--upstream", default=DEFAULT_ENDPOINT,
                   help=f"the PLC's OPC-UA endpoint (default {DEFAULT_ENDPOINT})")
    a.add_argument("--endpoint", default=AGGREGATOR_ENDPOINT,
                   help=f"this server's endpoint, where the readers connect (default {AGGREGATOR_ENDPOINT})")
    g = _security_args(a, "aggregator")
    g.add_argument("--users", type=Path, default=USERS_DEFAULT, metavar="FILE",
                   help=f"the readers' password file (python -m jaxforge.deploy user add; default {USERS_DEFAULT})")
    g.add_argument("--host", action="append", default=[], metavar="NAME",
                   help="a host name or address the aggregator is reached at, for its certificate (repeatable)")
    g.add_argument("--user", default="aggregator", help="user name on the PLC (role operator; default aggregator)")
    g.add_argument("--password-file", type=Path, default=None, metavar="FILE",
                   help=f"file holding the PLC password (default: the environment variable {PASSWORD_ENV})")
    g.add_argument("--policy", choices=("Basic256Sha256", "Aes256Sha256RsaPss"), default="Basic256Sha256",
                   help="security policy on the PLC, SignAndEncrypt (default Basic256Sha256)")
    a.add_argument("--interval", type=float, default=0.1, metavar="S",
                   help="publishing interval of the subscription on the PLC (default 0.1 s)")
    g = sub.add_parser("plot", help="figures of a controller log: exit temperature per piece, powers over time")
    g.add_argument("log", type=Path, help="the record of `control` (.sqlite) or a line log (CSV, and its .pieces.csv)")
    g.add_argument("--out", type=Path, default=None, help="folder for the PNGs (default: beside the log)")
    g.add_argument("--line", default="default", metavar="FILE",
                   help="line description of the logged line: which pyrometer is after each controlled zone "
                        "(default: the shipped line)")
    e = sub.add_parser("export", help="a controller's record as the line log (CSV: what the calibration reads)")
    e.add_argument("record", type=Path, help="the SQLite record of control --record")
    e.add_argument("--out", type=Path, required=True, metavar="FILE.csv",
                   help="the cycle log; FILE.pieces.csv and FILE.events.csv beside it")
    k = sub.add_parser("certs", help="make an application's certificate (if it has none) and trust peers")
    k.add_argument("--app", choices=sorted(PKI_DEFAULT), default="plc",
                   help="whose certificate: the PLC (serve-twin), the controller, the operator screen (hmi), the "
                        "aggregating server (aggregate), or another client (default plc)")
    k.add_argument("--pki", type=Path, default=None, metavar="DIR", help="certificate folder (default pki/<app>)")
    k.add_argument("--host", action="append", default=[], metavar="NAME", help="host name or address (repeatable)")
    k.add_argument("--trust", type=Path, action="append", default=[], metavar="CERT",
                   help="copy a peer's certificate (DER or PEM) into trusted/ (repeatable)")
    u = sub.add_parser("user", help="add, remove or list the users of the PLC's password file")
    u.add_argument("action", choices=("add", "remove", "list"))
    u.add_argument("name", nargs="?", default=None)
    u.add_argument("--role", choices=("operator", "controller", "engineer"), default="operator")
    u.add_argument("--users", type=Path, default=USERS_DEFAULT, metavar="FILE", help=f"default {USERS_DEFAULT}")
    u.add_argument("--password-file", type=Path, default=None, metavar="FILE",
                   help=f"read the password from a file (default: {PASSWORD_ENV}, else asked)")
    return p


def _password(args) -> str | None:
    if args.password_file is not None:
        if not args.password_file.is_file():
            raise FileNotFoundError(f"--password-file {args.password_file} does not exist")
        return args.password_file.read_text().strip()
    return os.environ.get(PASSWORD_ENV)


def _server_security(args):
    from jaxforge.deploy.security import PasswordFile, Pki, ServerSecurity

    users = PasswordFile(args.users) if args.users.is_file() else None
    if args.insecure:
        print(INSECURE_WARNING, file=sys.stderr)
        return ServerSecurity(users=users, insecure=True)
    if users is None or not users.users:
        raise ValueError(f"no users in {args.users}: add one with python -m jaxforge.deploy user add controller "
                         f"--role controller --users {args.users} (or --insecure for a local demo)")
    return ServerSecurity(pki=Pki(args.pki), users=users, hosts=tuple(args.host))


def _client_security(args):
    from jaxforge.deploy.security import ClientSecurity, Pki

    if args.insecure:
        print(INSECURE_WARNING, file=sys.stderr)
        return ClientSecurity(insecure=True)
    password = _password(args)
    if password is None:
        raise ValueError(f"no password for user {args.user!r}: --password-file FILE or {PASSWORD_ENV}")
    return ClientSecurity(pki=Pki(args.pki), user=args.user, password=password, policy=args.policy)


def _certs(args) -> int:
    from jaxforge.deploy.security import AGGREGATOR_URI, CLIENT_URI, CONTROLLER_URI, HMI_URI, SERVER_URI, Pki, \
        fingerprint

    uri = {"plc": SERVER_URI, "controller": CONTROLLER_URI, "hmi": HMI_URI, "client": CLIENT_URI,
           "aggregator": AGGREGATOR_URI}[args.app]
    pki = Pki(args.pki or PKI_DEFAULT[args.app])
    made = pki.ensure(f"jaxforge {args.app}", uri, tuple(args.host))
    print(f"{'made' if made else 'kept'} {pki.cert} ({uri}, sha256 {fingerprint(pki.cert.read_bytes())}...)")
    for cert in args.trust:
        if not cert.is_file():
            raise FileNotFoundError(f"--trust {cert} does not exist")
        out = pki.trust(cert, cert.parent.parent.name if cert.parent.name == "own" else None)
        print(f"trusted {cert} as {out} (sha256 {fingerprint(out.read_bytes())}...)")
    return 0


def _user(args) -> int:
    from jaxforge.deploy.security import PasswordFile

    users = PasswordFile(args.users)
    if args.action == "list":
        for name, (role, _) in sorted(users.users.items()):
            print(f"{name} {role}")
        return 0
    if not args.name:
        raise ValueError(f"user {args.action} needs a user name")
    if args.action == "remove":
        users.remove(args.name)
        print(f"removed {args.name} from {args.users}")
        return 0
    password = _password(args)
    if password is None:
        password = getpass.getpass(f"password for {args.name}: ")
        if getpass.getpass("again: ") != password:
            raise ValueError("the two passwords differ")
    users.add(args.name, args.role, password)
    print(f"{args.name} ({args.role}) in {args.users}")
    return 0


def _hmi(args) -> int:
    from jaxforge.deploy.hmi import DEFAULT_HTTP, Hmi, PlcReader, RecordReader, parse_http, serve
    from jaxforge.deploy.security import HMI_URI, ClientSecurity, Pki
    from jaxforge.twin import resolve_line

    host, port = parse_http(args.http or DEFAULT_HTTP)
    if not (np.isfinite(args.refresh) and 0.05 <= args.refresh <= 60):
        raise ValueError(f"--refresh must be in [0.05, 60] s, got {args.refresh}")
    if not 1 <= args.bars <= 100:
        raise ValueError(f"--bars must be in 1..100, got {args.bars}")
    if not str(args.endpoint).startswith("opc.tcp://"):
        raise ValueError(f"--endpoint must be an OPC-UA endpoint opc.tcp://HOST:PORT/..., got {args.endpoint!r}")
    from jaxforge.twin.description import LineFileError

    try:
        plant = resolve_line(args.line)
    except LineFileError as err:
        raise ValueError(f"--line: {err}") from None
    record = None
    if args.record is not None:
        record = RecordReader(args.record, bars=args.bars)
        record.check()  # a file that is no record: an error now; a record not made yet is waited for
    if args.insecure:
        print(INSECURE_WARNING, file=sys.stderr)
        security = ClientSecurity(insecure=True, uri=HMI_URI)
    else:
        password = _password(args)
        if password is None:
            raise ValueError(f"no password for user {args.user!r}: --password-file FILE or {PASSWORD_ENV} (or "
                             f"--insecure against a demo PLC)")
        security = ClientSecurity(pki=Pki(args.pki), user=args.user, password=password, policy=args.policy,
                                  uri=HMI_URI)
    if host not in ("127.0.0.1", "localhost", "::1"):
        print(f"note: --http {host}: the page (read only, no login) is open to anyone who reaches {host}:{port}",
              file=sys.stderr)
    hmi = Hmi(plant, PlcReader(plant, args.endpoint, security, refresh=args.refresh), record)
    try:
        asyncio.run(serve(hmi, host, port))
    except KeyboardInterrupt:
        pass
    return 0


def _aggregate(args) -> int:
    from jaxforge.deploy.aggregate import Aggregator
    from jaxforge.deploy.security import AGGREGATOR_URI, ClientSecurity, PasswordFile, Pki, ServerSecurity

    for flag, value in (("--upstream", args.upstream), ("--endpoint", args.endpoint)):
        if not str(value).startswith("opc.tcp://"):
            raise ValueError(f"{flag} must be an OPC-UA endpoint opc.tcp://HOST:PORT/..., got {value!r}")
    if not (np.isfinite(args.interval) and 0.01 <= args.interval <= 60):
        raise ValueError(f"--interval must be in [0.01, 60] s, got {args.interval}")
    if args.insecure:
        print(INSECURE_WARNING, file=sys.stderr)
        upstream = ClientSecurity(insecure=True, uri=AGGREGATOR_URI)
        users = PasswordFile(args.users) if args.users.is_file() else None
        security = ServerSecurity(users=users, insecure=True, anonymous_role="operator")
    else:
        password = _password(args)
        if password is None:
            raise ValueError(f"no password for user {args.user!r} on the PLC: --password-file FILE or "
                             f"{PASSWORD_ENV} (or --insecure against a demo PLC)")
        users = PasswordFile(args.users) if args.users.is_file() else None
        if users is None or not users.users:
            raise ValueError(f"no users in {args.users}: add the readers with python -m jaxforge.deploy user add hmi "
                             f"--role operator --users {args.users} (or --insecure for a local demo)")
        pki = Pki(args.pki)
        # One certificate for both sides, made here with the names the readers reach it at.
        pki.ensure("jaxforge aggregator", AGGREGATOR_URI, tuple(args.host))
        upstream = ClientSecurity(pki=pki, user=args.user, password=password, policy=args.policy, uri=AGGREGATOR_URI)
        security = ServerSecurity(pki=pki, users=users, hosts=tuple(args.host), anonymous_role="operator")
    agg = Aggregator(args.upstream, args.endpoint, upstream, security, interval=args.interval)
    try:
        asyncio.run(agg.run())
    except KeyboardInterrupt:
        pass
    return 0


def _mw(values):
    return None if values is None else np.asarray(values) * 1e6


def _serve(args) -> int:
    from jaxforge.deploy.plc import EfficiencyDrift, TwinPLC
    from jaxforge.experiment import Experiment, build_env
    from jaxforge.twin import resolve_line

    # The drift flag first: a typo is an error at once, not after the env is built.
    drift = EfficiencyDrift.parse(args.drift, resolve_line(args.line).n_zones) if args.drift else None
    security = _server_security(args)  # and no users: an error before the env is built
    if args.mode != "production" and args.stops != "on":
        raise ValueError("--stops: only --mode production has stops nobody announces")
    exp = Experiment().replace(line={"file": args.line}, env={"mode": args.mode, "scenario": args.scenario})
    faults = dict(noise=args.pyrometer_noise, zone_bias=args.pyrometer_bias, dropout=args.pyrometer_dropout,
                  stuck_rate=args.pyrometer_stuck, scale_fraction=args.scale)
    if not 0 <= args.pyrometer_bias <= 500:
        raise ValueError(f"--pyrometer-bias must be in [0, 500] K, got {args.pyrometer_bias}")
    faulty = any(v != 0 for v in faults.values())
    env, params = build_env(exp.validate(), observation="full", sensors="faulty" if faulty else "ideal",
                            plant=args.plant, pyrometer_faults=faults if faulty else None, safety_filter="off")
    plc = TwinPLC(env, params, endpoint=args.endpoint, speedup=args.speedup, seed=args.seed,
                  recipe_w=_mw(args.recipe), soft_sensor=args.soft_sensor, drift=drift,
                  security=security, retain=args.retain,
                  stops=args.stops == "on" if args.mode == "production" else None)

    async def main():
        await plc.start_server()
        try:
            await plc.run(bars=args.bars)
        finally:
            await plc.stop_server()
            plc.close()

    asyncio.run(main())
    print(json.dumps({"bars": len(plc.finished), "rejected_writes": plc.rejected, "intrusions": plc.intrusion_count}))
    return 0


def _control(args) -> int:
    from jaxforge.deploy.edge import EdgeController, PolicyModel

    security = _client_security(args)  # a missing password is an error before the models load
    if args.controller == "mpc":
        from jaxforge.control import MpcConfig

        if args.hold_run is not None:
            raise ValueError("--hold-run: with --controller mpc the MPC drives the warm hold and the restart itself")
        settings = {k: v for k, v in (("horizon", args.mpc_horizon), ("iterations", args.mpc_iterations),
                                      ("members", args.mpc_members)) if v is not None}
        config = MpcConfig(**settings)
        config.validate()  # bad settings fail here, before anything loads or compiles
        normal, hold = PolicyModel.mpc(args.run_dir, config, safety_filter=args.safety_filter == "on"), None
    else:
        if any(v is not None for v in (args.mpc_horizon, args.mpc_iterations, args.mpc_members)):
            raise ValueError("--mpc-horizon/--mpc-iterations/--mpc-members need --controller mpc")
        on = args.safety_filter == "on"
        normal = PolicyModel.load(args.run_dir, safety_filter=on)
        hold = PolicyModel.load(args.hold_run, safety_filter=on) if args.hold_run else None
    if args.line is not None:
        from jaxforge.twin import load_line

        load_line(args.line).check_layout(normal.plant, "--line")  # the layout the run was trained for
    thresholds = None
    if args.drift_thresholds is not None:
        from jaxforge.estimate.drift import thresholds_from_dict

        data = json.loads(args.drift_thresholds.read_text())
        thresholds = thresholds_from_dict(normal.plant.n_zones, data.get("thresholds", data))
    record = args.record if args.record is not None or args.log is not None else Path("deploy/record.sqlite")
    ctl = EdgeController(normal, hold, endpoint=args.endpoint, recipe_w=_mw(args.recipe), log_csv=args.log,
                         record=record,
                         stale_periods=args.stale_periods, shadow=args.shadow, soft_sensor=args.soft_sensor,
                         drift_thresholds=thresholds, security=security, controller_id=args.controller_id)
    try:
        summary = asyncio.run(ctl.run(bars=args.bars))
    except KeyboardInterrupt:
        summary = ctl.summary()
    finally:
        ctl.close()
    print(json.dumps(summary, indent=2, allow_nan=False))
    return 0


def plot_log(log_path: Path, out_dir: Path, line="default") -> list[Path]:
    """Figures of a controller's line log (jaxforge.twin.linelog): the exit temperature per piece of every
    finished bar (``<log>.pieces.csv``) and, over line time, what the controller wrote to each controlled zone
    with the pyrometer after it (``line``: the line description that says which one that is)."""
    from jaxforge.evaluate.figures import plot_exit_per_piece
    from jaxforge.twin import resolve_line
    from jaxforge.twin.linelog import pieces_path
    from jaxforge.twin.plot import _pyplot

    plant = resolve_line(line)

    if not log_path.is_file():
        raise FileNotFoundError(f"log file {log_path} does not exist")
    if log_path.suffix in (".sqlite", ".db"):  # a record: drawn from its export
        from jaxforge.deploy.record import export

        csv_path = out_dir / f"{log_path.stem}.csv"
        export(log_path, csv_path)
        log_path = csv_path
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    ppath = pieces_path(log_path)
    if ppath.is_file():
        rows = [(int(float(r["bar"])), int(float(r["piece"])), float(r["exit_temperature_c"]))
                for r in csv.DictReader(open(ppath, newline=""))]
        if rows:
            bars = sorted({b for b, _, _ in rows})
            n = max(k for _, k, _ in rows) + 1
            exit_t = np.full((len(bars), n), np.nan)
            for b, k, t in rows:
                exit_t[bars.index(b), k] = t
            written.append(plot_exit_per_piece({"deployed controller": exit_t},
                                               out_dir / "deploy_exit_per_piece.png"))
    with open(log_path, newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r.get("status") in ("ok", "shadow")]
    if rows:
        plt = _pyplot()
        t = np.array([float(r["time_s"]) for r in rows])
        fig, (a0, a1) = plt.subplots(2, 1, figsize=(11, 6), sharex=True, layout="constrained")
        zones = [int(k[len("setpoint_"):-len("_w")]) for k in rows[0] if k.startswith("setpoint_") and k.endswith("_w")]
        value = lambda r, k: float(r[k]) if r.get(k, "") != "" else np.nan  # noqa: E731
        after = dict(zip((z + 1 for z in plant.controlled_zones), plant.pyrometer_after_zone()))
        for z in zones:
            a0.plot(t, [value(r, f"setpoint_{z}_w") / 1e6 for r in rows], label=f"zone {z}")
            if z in after and f"pyrometer_{after[z] + 1}_c" in rows[0]:
                j = after[z] + 1
                a1.plot(t, [value(r, f"pyrometer_{j}_c") for r in rows], label=f"pyrometer {j} (after zone {z})")
        a0.set_ylabel("setpoint (MW)")
        a1.set_ylabel("temperature (C)")
        a1.set_xlabel("line time (s)")
        a0.legend(fontsize=8)
        a1.legend(fontsize=8)
        fig.savefig(out_dir / "deploy_cycles.png", dpi=110)
        plt.close(fig)
        written.append(out_dir / "deploy_cycles.png")
    return written


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    logging.getLogger("asyncua").setLevel(logging.WARNING)
    try:
        if args.command == "serve-twin":
            return _serve(args)
        if args.command == "control":
            return _control(args)
        if args.command == "hmi":
            return _hmi(args)
        if args.command == "aggregate":
            return _aggregate(args)
        if args.command == "export":
            from jaxforge.deploy.record import export

            print(json.dumps(export(args.record, args.out)))
            return 0
        if args.command == "certs":
            return _certs(args)
        if args.command == "user":
            return _user(args)
        for path in plot_log(args.log, args.out or args.log.parent, args.line):
            print(f"wrote {path}")
        return 0
    except (ValueError, FileNotFoundError, SetupError, RecordLocked) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except ImportError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
