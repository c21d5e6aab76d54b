"""``python bench/twin_loop.py --run runs/normal-0``: the digital-twin loop end to end, over OPC-UA.

Every step is the command a user runs, as a subprocess, on the test plant that is not the twin
(jaxforge/data/lines/mismatched.toml: efficiency above Curie 4 % lower in every zone, in-coil emissivity
0.15, diameter 132 mm, axial conduction), bars drawn from the ``stock`` scenario (the training scenario's
stock temperature, profile and positions on the plant's fixed physics), 3 K pyrometer noise, 1 % dropouts:

1. ``before``: ``serve-twin --plant mismatched`` plays the plant, ``control RUN`` drives it with the
   deployed DRL_n (trained on the default line) for ``--bars`` bars and logs them (the line log); a second
   run on other bars is the held-out log of the calibration.
2. ``calibrate``: ``python -m jaxforge.calibrate`` fits ``--fit`` from the first log, validated on the
   second; writes the fitted line file.
3. ``adapt``: ``train.py --line fitted.toml --init-from RUN`` fine-tunes the policy on the fitted twin
   (``--adapt-steps`` env steps, ``--adapt-seeds`` seeds, each from seed 0 of RUN), evaluated by train.py on
   the ``mismatch`` scenario (the test plant under the fitted twin).
4. ``after``: the same plant, the same bars as in 1 (same seed), driven by the adapted policy.
5. ``drift``: the same plant drifting during the run (``serve-twin --drift 2:-0.10:7000:3600``: zone 2's
   efficiency falling 10 % over an hour of line time from 7000 s on, once the detector is armed) under the
   adapted controller: when the drift alarm is raised, and the recalibration (``--from-time``: the bars that
   entered after the ramp) from the fitted line: what it finds for zone 2.

Stages whose outputs exist in ``--work`` are not run again (delete the folder to start over).  Writes
``--out`` (bench/twin_loop.json) and the figure docs/twin_loop.png.  About 40 minutes on the 2-core CPU.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from throughput import machine  # noqa: E402

from jaxforge.twin import MISMATCHED_LINE_FILE, default_line  # noqa: E402
from jaxforge.twin.linelog import read_log  # noqa: E402

PLANT_FAULTS = ["--pyrometer-noise", "3", "--pyrometer-dropout", "0.01"]
#: The bars' spread of the training scenario (stock temperature, profile, head and hold positions) on the test
#: plant's fixed physics: hidden parameters that stay the same from bar to bar, as the calibration's target
#: assumes.  (Under "train", efficiency, diameter, emissivity and specific heat vary per bar as well; the
#: fit then cannot come closer than that spread: bench/twin_loop.py --scenario train shows by how much.)
SCENARIO = "stock"


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"opc.tcp://127.0.0.1:{s.getsockname()[1]}/jaxforge/"


def opcua_run(run_dir: Path, log: Path, bars: int, seed: int, speedup: float, scenario: str = SCENARIO, extra_plant=(),
              timeout=3600):
    """One OPC-UA session on loopback (``--insecure``: both ends on this machine, no certificates to set up):
    the test plant served, the controller driving it for ``bars`` bars; the controller's summary (JSON)."""
    endpoint = free_endpoint()
    server = subprocess.Popen(
        [sys.executable, "-m", "jaxforge.deploy", "serve-twin", "--insecure", "--endpoint", endpoint, "--speedup", str(speedup),
         "--plant", str(MISMATCHED_LINE_FILE), "--scenario", scenario, "--seed", str(seed), *PLANT_FAULTS,
         *extra_plant],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        ctl = subprocess.run([sys.executable, "-m", "jaxforge.deploy", "control", str(run_dir), "--insecure", "--endpoint", endpoint,
                              "--bars", str(bars), "--log", str(log)],
                             cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    finally:
        server.terminate()
        server.wait(30)
    if ctl.returncode != 0:
        raise RuntimeError(f"control failed ({ctl.returncode}):\n{ctl.stderr[-3000:]}")
    return json.loads(ctl.stdout[ctl.stdout.index("{"):])


def command(args, what):
    print(f"[{time.strftime('%H:%M:%S')}] {what}: {' '.join(map(str, args))}", flush=True)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, *map(str, args)], cwd=ROOT, check=True)
    return time.perf_counter() - t0


def exits(log: Path, line) -> np.ndarray:
    """Every piece's logged exit temperature (C), bars in log order, pieces in cutting order."""
    lg = read_log(log, line)
    return np.stack([lg.pieces[b][::-1] for b in lg.bars if b in lg.pieces])


def quality(t: np.ndarray, spec) -> dict:
    """The pieces' figures against the line's windows (``spec``: :class:`jaxforge.twin.spec.ProcessSpec`)."""
    frac = spec.fractions(t)
    return {"bars": int(t.shape[0]), "pieces": int(t.size), "desired_percent": 100 * frac["desired"],
            "required_percent": 100 * frac["required"], "mean_abs_error_k": float(np.mean(np.abs(t - spec.target))),
            "min_c": float(t.min()), "max_c": float(t.max())}


def stage(path: Path, make):
    """Runs ``make`` (which writes and returns a JSON-able record) unless ``path`` holds one."""
    if path.is_file():
        return json.loads(path.read_text())
    rec = make()
    path.write_text(json.dumps(rec, indent=2))
    return rec


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, default=ROOT / "runs" / "normal-0", help="the deployed DRL_n run")
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "twin_loop", help="logs, fitted line, adapted run")
    ap.add_argument("--bars", type=int, default=20)
    ap.add_argument("--val-bars", type=int, default=10)
    ap.add_argument("--drift-bars", type=int, default=24)
    ap.add_argument("--drift-onset", type=float, default=7000.0, help="line time (s) at which the drift starts")
    ap.add_argument("--speedup", type=float, default=50.0)
    ap.add_argument("--fit", default="k_hot,emissivity_coil,diameter")
    # PPO from a trained policy moves slowly (5 M steps x 3 seeds: 82-86 % desired on the fitted twin, from
    # 63 %); the gradient fine-tuning through the fitted twin does the adaptation, after one PPO chunk that
    # refits the value function (it is what PPO's chunking allows as the least).
    ap.add_argument("--adapt-steps", type=int, default=1, help="PPO env steps (rounded up to one chunk)")
    ap.add_argument("--adapt-finetune-steps", type=int, default=300, help="gradient fine-tuning steps")
    ap.add_argument("--adapt-seeds", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("twin_loop.json"))
    ap.add_argument("--figure", type=Path, default=ROOT / "docs" / "twin_loop.png")
    ap.add_argument("--scenario", default=SCENARIO, help="serve-twin's bar scenario (default %(default)s)")
    args = ap.parse_args(argv)
    if not (args.run / "config.json").is_file():
        ap.error(f"--run {args.run}: not a run directory (train.py --num-envs 2048 makes runs/normal-0)")
    w = args.work.resolve()
    w.mkdir(parents=True, exist_ok=True)
    base = default_line()
    spec = base.spec
    out = {"machine": machine(), "plant": str(MISMATCHED_LINE_FILE.relative_to(ROOT)), "faults": " ".join(PLANT_FAULTS),
           "speedup": args.speedup, "run": str(args.run), "scenario": args.scenario}

    # 1. the deployed policy on the plant, logged
    out["before"] = stage(w / "before.json", lambda: opcua_run(args.run, w / "before.csv", args.bars, 11, args.speedup, args.scenario))
    out["before_held_out"] = stage(w / "val.json", lambda: opcua_run(args.run, w / "val.csv", args.val_bars, 12,
                                                                     args.speedup, args.scenario))
    # 2. calibration
    fitted = w / "fitted.toml"
    if not fitted.is_file():
        out["calibrate_seconds"] = command(["-m", "jaxforge.calibrate", w / "before.csv", "--fit", args.fit,
                                            "--validate", w / "val.csv", "--out", fitted], "calibrate")
    out["calibration"] = json.loads(fitted.with_suffix(".report.json").read_text())
    # 3. adaptation
    adapted = w / "adapted"
    if not (adapted / "eval.json").is_file():
        out["adapt_seconds"] = command(
            ["train.py", "--line", fitted, "--init-from", args.run, "--runs-dir", w, "--name", "adapted",
             "--test-plant", "mismatched", "--num-seeds", args.adapt_seeds, "--num-envs", 2048,
             "--total-timesteps", args.adapt_steps, "--finetune-steps", args.adapt_finetune_steps,
             "--eval-scenarios", "mismatch", "held-out", "--eval-optimum-episodes", 0], "adapt")
    out["eval_adapted"] = json.loads((adapted / "eval.json").read_text())
    if (args.run / "eval.json").is_file():
        out["eval_before"] = json.loads((args.run / "eval.json").read_text())
    # 4. the same plant, the same bars, the adapted policy
    out["after"] = stage(w / "after.json", lambda: opcua_run(adapted, w / "after.csv", args.bars, 11, args.speedup, args.scenario))
    # 5. drift during a run, detected, recalibrated
    # The drift starts once the detector is armed: it compares the zone gains with this run's own reference,
    # bars 3-7 (DriftConfig.reference_skip, reference_bars); a drift inside those bars becomes the reference.
    drift = f"2:-0.10:{args.drift_onset:g}:3600"
    out["drift"] = stage(w / "drift.json", lambda: opcua_run(adapted, w / "drift.csv", args.drift_bars, 13, args.speedup,
                                                              args.scenario, extra_plant=["--drift", drift]))
    refit = w / "refitted.toml"
    if not refit.is_file():
        command(["-m", "jaxforge.calibrate", w / "drift.csv", "--line", fitted, "--fit", "k_hot",
                 "--from-time", args.drift_onset + 3600, "--out", refit], "recalibrate after the drift")
    out["recalibration"] = json.loads(refit.with_suffix(".report.json").read_text())

    for name in ("before", "before_held_out", "after", "drift"):
        log = {"before": "before", "before_held_out": "val", "after": "after", "drift": "drift"}[name]
        out[name]["logged_quality"] = quality(exits(w / f"{log}.csv", base), spec)
    args.out.write_text(json.dumps(out, indent=2, allow_nan=False))
    figure(w, base, args.figure)
    print(json.dumps({k: out[k]["logged_quality"] for k in ("before", "after", "drift")}, indent=2))
    return 0


def figure(w: Path, line, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(12, 4), sharey=True)
    for a, (name, label) in zip(ax, (("before", "deployed DRL_n (default twin)"),
                                     ("after", "adapted DRL_n (fitted twin)"))):
        t = exits(w / f"{name}.csv", line)
        x = np.arange(t.shape[1])
        a.fill_between(x, np.percentile(t, 5, 0), np.percentile(t, 95, 0), alpha=0.3, label="5-95 % of bars")
        a.plot(x, np.median(t, 0), label="median")
        a.plot(x, t.min(0), "k:", lw=0.8, label="min / max")
        a.plot(x, t.max(0), "k:", lw=0.8)
        s = line.spec
        a.axhspan(s.desired_low, s.desired_high, color="g", alpha=0.1,
                  label=f"desired {s.desired_low:.0f}-{s.desired_high:.0f} C")
        a.axhline(s.required_low, color="r", lw=0.6)
        a.axhline(s.required_high, color="r", lw=0.6, label=f"required {s.required_low:.0f}-{s.required_high:.0f} C")
        a.set_title(f"{label}: {t.shape[0]} bars on the test plant")
        a.set_xlabel("piece (cutting order)")
    ax[0].set_ylabel("exit temperature (C), logged over OPC-UA")
    ax[0].legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    raise SystemExit(main())
