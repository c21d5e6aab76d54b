"""``python bench/drift.py``: how fast the drift detector flags a drifting zone, and how often it alarms on
a line that does not drift, measured offline (no OPC-UA): the plant env, the controller's estimator and the
detector in one jitted ``lax.scan`` over consecutive bars, vmapped over seeds, the estimator's learnt line
(gains, loss, biases) and the detector's state carried from bar to bar as the edge controller carries them.

* The plant runs the recipe powers (the controlled zones at the line file's ``production_power_mw``): the
  detector watches the line, whoever drives it.  Its pyrometers are faulty as in the "mismatch" scenario
  (``SENSOR_FAULTS["mismatch"]``: 3 K noise, one pyrometer per zone 5 K off, drawn per bar, 1 % dropouts).
* Cases: ``calibrated`` (the twin's own physics, every bar the nominal one: a twin that matches its plant),
  ``production`` (the twin's physics with bars and physics drawn per bar from the training ranges: stock
  temperature and profile, efficiency +-3 %, diameter +-1.5 %, emissivity 0.7-0.9), ``test-plant`` (the
  mismatched line, jaxforge/data/lines/mismatched.toml, under the "mismatch" scenario: the twin is off by
  design, so alarms without drift are the detector being right).
* Thresholds: from ``--calibration-seeds`` no-drift runs of the calibrated case
  (:func:`jaxforge.estimate.drift.thresholds_from_record`); every figure below is on other seeds.
* Per case: ``--bars`` bars without drift (false alarms per ``--bars`` bars), and a drift of ``--fraction``
  of one zone's efficiency above the Curie point (``--zone``, 1-based) starting inside bar ``--warmup``
  (at a seed-dependent point of it), as a step and as a ``--ramp-s`` ramp (the same drift as
  ``serve-twin --drift``): bars to detection, counted from the bar in which the drift starts (1: flagged in
  that bar) to the bar in which the alarm is raised.

Prints JSON and writes bench/drift.json (``--out``).  About 9 minutes on the 2-core CPU with the defaults.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from throughput import machine  # noqa: E402

from jaxforge.batching import batched_with  # noqa: E402
from jaxforge.env.scenarios import SENSOR_FAULTS  # noqa: E402
from jaxforge.estimate import drift as D  # noqa: E402
from jaxforge.estimate import measurement  # noqa: E402
from jaxforge.experiment import Experiment, build_env  # noqa: E402

CASES = {
    "calibrated": dict(plant=None, scenario="nominal"),
    "production": dict(plant=None, scenario="train"),
    "test-plant": dict(plant="mismatched", scenario="mismatch"),
}
SIGNAL_SETS = ("both", "gain", "innovation")


def make_env(case: str, segments: int = 40, members: int = 32):
    """The plant env of a case (faulty pyrometers) and its params; its estimator is the controller's."""
    spec = CASES[case]
    exp = Experiment().replace(line={"segments": segments})
    env, params = build_env(exp.validate(), spec["scenario"], observation="full", sensors="faulty",
                            plant=spec["plant"], pyrometer_faults=dict(SENSOR_FAULTS["mismatch"]))
    if members != env.estimator.config.n_members:
        import dataclasses

        from jaxforge.estimate import Estimator

        core = env.unwrapped
        core.estimator = Estimator(dataclasses.replace(core.estimator.config, n_members=members))
    return env, params


def progress(t, onset, ramp):
    """The drift's progress at line time ``t`` (traced onset and ramp; the formula of
    ``jaxforge.deploy.plc.EfficiencyDrift.progress``)."""
    ramped = jnp.clip((t - onset) / jnp.maximum(ramp, 1e-6), 0.0, 1.0)
    return jnp.where(ramp > 0, ramped, (t >= onset).astype(jnp.float32))


def simulator(env, params, n_bars: int, zone: int, record_innovations: bool = False):
    """``run(keys, thresholds, fraction, onset_s, ramp_s)``, jitted and vmapped over seeds (``keys`` and the
    drift's arrays have a leading seed axis; ``zone`` is 0-based, static).  Per bar it returns the
    estimator's bar-end gains, the largest innovation CUSUMs of the bar, the gain CUSUMs after the bar, the
    detector's latched alarm, the line time at the bar's end and, with ``record_innovations``, every
    period's zone innovation statistic and reading count (for thresholds)."""
    est, ep = env.estimator, params.estimator
    plant = env.config.plant
    cfg = D.DriftConfig.for_line(plant)
    recipe = jnp.asarray(plant.recipe_power[list(plant.controlled_zones)], jnp.float32)
    action = env.power_to_action(recipe, params)
    n_steps = int(params.max_steps)
    period = jnp.float32(params.line.control_period)
    n_zones = plant.n_zones
    select = jnp.arange(n_zones) == zone

    def one(key, thr, fraction, onset, ramp):
        k0, key = jax.random.split(key)
        _, s0 = env.reset(k0, params)
        e0 = est.init(ep, jax.random.fold_in(k0, 7), s0.line.tail[0])
        inf = jnp.full(n_zones, jnp.inf, jnp.float32)

        def bar(carry, kb):
            e, d, t, alarm_t = carry
            k_reset, k_steps = jax.random.split(kb)
            _, s = env.reset(k_reset, params)  # the next bar, drawn from the scenario (as the PLC does)
            base = s.params.efficiency_above_curie
            e = est.new_bar(ep, e, s.line.tail[0])

            def step(c, k):
                s, e, d, t, done, top, alarm_t = c
                scale = 1.0 + fraction * progress(t, onset, ramp) * select
                s = s.replace(params=s.params.replace(efficiency_above_curie=base * scale))
                _, s2, _, term, trunc, info = env.step_env(k, s, action, params)
                m = measurement(s2.sensing.reading, s2.sensing.present, info["zone_power"], s2.line.tail[0],
                                s2.line.mode)
                e2, innovation = D.update_with_innovation(est, ep, e, m)
                d2 = D.cycle(cfg, thr, d, innovation)
                # The PLC starts the next bar in the period the bar ends: the controller never sees that period.
                keep = ~done & ~term
                pick = lambda a, b: jax.tree.map(lambda x, y: jnp.where(keep, x, y), a, b)  # noqa: E731
                e, d = pick(e2, e), pick(d2, d)
                t = t + jnp.where(done, 0.0, period)
                alarm_t = jnp.where(d.alarm & jnp.isinf(alarm_t), t, alarm_t)
                top = jnp.maximum(top, jnp.stack([d.innovation_colder, d.innovation_hotter]))
                done = done | term | trunc
                rec = ()
                if record_innovations:
                    z, count = D.zone_innovation(cfg, innovation)
                    rec = (jnp.where(keep, z, 0.0), jnp.where(keep, count, 0.0))
                return (s2, e, d, t, done, top, alarm_t), rec

            c0 = batched_with((s, e, d, t, jnp.asarray(False), jnp.zeros((2, n_zones), jnp.float32), alarm_t), kb)
            (s, e, d, t, _, top, alarm_t), rec = jax.lax.scan(step, c0, jax.random.split(k_steps, n_steps))
            gain = jnp.mean(e.gain, 0)
            d = D.bar_end(cfg, thr, d, gain)
            alarm_t = jnp.where(d.alarm & jnp.isinf(alarm_t), t, alarm_t)
            out = dict(gain=gain, innovation_top=top, gain_cusum=jnp.stack([d.gain_colder, d.gain_hotter]),
                       alarm=d.alarm, direction=d.direction, t_end=t, exit=jnp.nanmean(s.line.exit_temperature[0]),
                       loss=jnp.mean(e.loss))
            if record_innovations:
                out["z"], out["count"] = rec
            return (e, d, t, alarm_t), out

        carry0 = batched_with((e0, D.init(cfg), jnp.asarray(0.0, jnp.float32), inf), key)  # vmapped: traced once
        (_, _, _, alarm_t), out = jax.lax.scan(bar, carry0, jax.random.split(key, n_bars))
        out["alarm_time"] = alarm_t
        return out

    run = jax.jit(jax.vmap(one, in_axes=(0, None, 0, 0, 0)))
    return run, cfg


def keys_of(seeds):
    return jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])


def run_case(sim, seeds, thr, fraction=0.0, onset=None, ramp=0.0):
    n = len(seeds)
    onset = np.full(n, 1e12) if onset is None else np.asarray(onset, np.float64)
    out = sim(keys_of(seeds), thr, jnp.full(n, fraction, jnp.float32), jnp.asarray(onset, jnp.float32),
              jnp.full(n, ramp, jnp.float32))
    return jax.device_get(out)


def thresholds_of(out, config, **kw):
    """Thresholds from no-drift runs (:func:`jaxforge.estimate.drift.thresholds_from_record`)."""
    n, bars, steps, zones = out["z"].shape
    return D.thresholds_from_record(out["z"].reshape(n, -1, zones), out["count"].reshape(n, -1, zones), out["gain"],
                                    config, **kw)


def cusum_hits(out, thr, signals: str, config) -> np.ndarray:
    """(seeds, bars, zones) whether the chosen signals' CUSUMs (numpy, on the recorded innovations and gains,
    with ``thr``) reach their alarm level inside or at the end of each bar.  With the thresholds the scan ran
    with it is the scan's own detector (checked in :func:`main`)."""
    z, count, gain = out["z"], out["count"], out["gain"]  # (seeds, bars, steps, zones), (seeds, bars, zones)
    n, bars, steps, zones = z.shape
    hits = np.zeros((n, bars, zones), bool)
    if signals in ("innovation", "both"):
        k, h = np.asarray(thr.innovation_k), np.asarray(thr.innovation_h)
        e = (z - np.asarray(thr.innovation_mean)) / np.asarray(thr.innovation_std)
        up = np.zeros((n, zones))
        down = np.zeros((n, zones))
        for b in range(bars):
            for i in range(steps):
                seen = count[:, b, i] > 0
                up = np.where(seen, np.maximum(0.0, up + e[:, b, i] - k), up)
                down = np.where(seen, np.maximum(0.0, down - e[:, b, i] - k), down)
                hits[:, b] |= (up >= h) | (down >= h)
    if signals in ("gain", "both"):
        k, h = np.asarray(thr.gain_k), np.asarray(thr.gain_h)
        e = D.reference_deviations(gain, config) / np.asarray(thr.gain_std)
        up = np.zeros((n, zones))
        down = np.zeros((n, zones))
        for b in range(bars):
            armed = np.isfinite(e[:, b])
            x = np.nan_to_num(e[:, b])
            up = np.where(armed, np.maximum(0.0, up + x - k), up)
            down = np.where(armed, np.maximum(0.0, down - x - k), down)
            hits[:, b] |= (up >= h) | (down >= h)
    return hits


def first_alarm_bar(out, thr, signals: str, config) -> np.ndarray:
    """(seeds, zones) the first bar (index) in which the chosen signals alarm (latched); -1: never."""
    hits = np.cumsum(cusum_hits(out, thr, signals, config), axis=1) > 0
    return np.where(hits.any(axis=1), np.argmax(hits, axis=1), -1)


def detection(out, thr, onset, zone, signals, config) -> dict:
    """Bars to detection of the drifting zone per seed (1: in the bar the drift starts in; -1: missed), and the
    other zones alarmed no later than it."""
    first = first_alarm_bar(out, thr, signals, config)  # (seeds, zones)
    b0 = np.argmax(out["t_end"] > np.asarray(onset)[:, None], axis=1)  # the bar the drift starts in
    hit = first[:, zone]
    bars = np.where(hit >= 0, hit - b0 + 1, -1)
    limit = np.where(hit >= 0, hit, np.iinfo(np.int64).max)
    others = [[k + 1 for k in range(first.shape[1]) if k != zone and 0 <= first[s, k] <= limit[s]]
              for s in range(first.shape[0])]
    early = int(np.sum(np.any((first >= 0) & (first < b0[:, None]), axis=1)))
    done = bars[bars > 0]
    return {"bars_to_detection": bars.tolist(), "missed": int(np.sum(bars < 0)), "alarm_before_onset": early,
            "max_bars": int(done.max()) if done.size == len(bars) else None, "other_zones_alarmed": others}


def false_alarms(out, thr, signals, config) -> dict:
    first = first_alarm_bar(out, thr, signals, config)
    return {"runs_with_alarm": int(np.sum((first >= 0).any(axis=1))),
            "zones_alarmed": [[int(k) + 1 for k in np.flatnonzero(f >= 0)] for f in first],
            "first_alarm_bar": [int(f[f >= 0].min()) if (f >= 0).any() else None for f in first]}


def evaluate(case, env, params, args, thr_sets: dict, primary: str) -> dict:
    """A case's no-drift and drift runs (the scan's detector with ``thr_sets[primary]``), judged with every
    threshold set and signal set."""
    zone = args.zone - 1
    thr = thr_sets[primary]
    t0 = time.time()
    long_sim, cfg = simulator(env, params, args.bars, zone, record_innovations=True)
    quiet = run_case(long_sim, args.seeds, thr)
    res = {"bars_no_drift": args.bars, "bar_duration_s": float(np.mean(np.diff(quiet["t_end"], axis=1))),
           "exit_mean_c": float(np.mean(quiet["exit"])),
           "gain_mean": np.mean(quiet["gain"][:, 5:], axis=(0, 1)).round(4).tolist(),
           "gain_std": np.std(quiet["gain"][:, 5:], axis=(0, 1)).round(4).tolist(),
           # What the filter settles at, run by run: the reason the gains are compared with the run's own
           # reference, not with the calibrated prior.
           "zone_gain_run_mean": np.mean(quiet["gain"][:, 5:, zone], axis=1).round(4).tolist(),
           "zone_gain_within_run_std": np.std(quiet["gain"][:, 5:, zone], axis=1).round(4).tolist(),
           "loss_scale_run": quiet["loss"][:, -1].round(3).tolist()}
    # The scan's detector against the numpy one on the same record (the same thresholds): the same bars.
    scan_first = np.where(quiet["alarm"].any(axis=1), np.argmax(quiet["alarm"], axis=1), -1)
    res["scan_detector_agrees"] = bool(np.array_equal(scan_first, first_alarm_bar(quiet, thr, "both", cfg)))
    short_sim, _ = simulator(env, params, args.warmup + args.after, zone, record_innovations=True)
    # The drift starts at a seed-dependent point of bar `warmup` (20-80 % into it).
    into = 0.2 + 0.6 * (np.arange(len(args.seeds)) / max(1, len(args.seeds) - 1))
    onset = (args.warmup + into) * res["bar_duration_s"]
    res["onset_s"] = onset.round(1).tolist()
    runs = {"no_drift": quiet}
    for name, ramp in (("step", 0.0), (f"ramp_{args.ramp_s:g}s", args.ramp_s)):
        runs[name] = run_case(short_sim, args.seeds, thr, args.fraction, onset, ramp)
    if args.save:
        for name, out in runs.items():
            np.savez_compressed(Path(args.save) / f"{case}_{name}.npz", onset=onset, **out)
    for name in runs:
        if name != "no_drift":
            res[f"{name}_exit_after_c"] = float(np.mean(runs[name]["exit"][:, -3:]))
            res[f"{name}_direction"] = runs[name]["direction"][:, -1, zone].tolist()
    for tname, t in thr_sets.items():
        block = {}
        for sig in SIGNAL_SETS:
            block[sig] = {"no_drift": false_alarms(quiet, t, sig, cfg)}
            for name in runs:
                if name != "no_drift":
                    block[sig][name] = detection(runs[name], t, onset, zone, sig, cfg)
        res[f"thresholds_{tname}"] = block
    res["seconds"] = round(time.time() - t0, 1)
    return res


def summary(result) -> dict:
    """The headline figures: per case, threshold set and signal set, false alarms and the worst bars to detection."""
    out = {}
    for case, res in result["cases"].items():
        for key, block in res.items():
            if not key.startswith("thresholds_"):
                continue
            for sig, r in block.items():
                row = {"false_alarm_runs": f"{r['no_drift']['runs_with_alarm']}/{len(result['seeds'])}"}
                for name, v in r.items():
                    if name != "no_drift":
                        row[name] = v["bars_to_detection"]
                out[f"{case} / {key[len('thresholds_'):]} / {sig}"] = row
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[100, 101, 102, 103, 104], help="evaluation seeds")
    ap.add_argument("--calibration-seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--bars", type=int, default=200, help="bars of the no-drift runs")
    ap.add_argument("--zone", type=int, default=2, help="drifting zone (1-based)")
    ap.add_argument("--fraction", type=float, default=-0.10)
    ap.add_argument("--ramp-s", type=float, default=3600.0)
    ap.add_argument("--warmup", type=int, default=10, help="bars before the one the drift starts in")
    ap.add_argument("--after", type=int, default=10, help="bars simulated from the drift's bar on")
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--segments", type=int, default=40)
    ap.add_argument("--margin", type=float, default=1.5, help="alarm level over the calibration's largest CUSUM")
    ap.add_argument("--innovation-k", type=float, default=0.5)
    ap.add_argument("--gain-shift", type=float, default=0.05)
    ap.add_argument("--own-thresholds", nargs="*", default=["production", "test-plant"], choices=list(CASES),
                    help="cases also judged with thresholds from their own no-drift calibration runs")
    ap.add_argument("--out", default=str(Path(__file__).with_name("drift.json")))
    ap.add_argument("--save", default=None, metavar="DIR", help="also save every run's record (npz) in DIR")
    args = ap.parse_args(argv)
    t_start = time.time()
    kw = dict(margin=args.margin, innovation_k=args.innovation_k, gain_shift=args.gain_shift)
    result = {"command": ("python bench/drift.py " + " ".join(argv if argv is not None else sys.argv[1:])).strip(),
              "seeds": args.seeds, "calibration_seeds": args.calibration_seeds, "bars": args.bars,
              "zone": args.zone, "fraction": args.fraction, "ramp_s": args.ramp_s, "policy": "recipe",
              "sensors": SENSOR_FAULTS["mismatch"], "machine": machine(), "cases": {}}

    # Thresholds from no-drift runs of the calibrated case, on seeds of their own.
    env, params = make_env("calibrated", args.segments)
    plant = env.config.plant
    if not 1 <= args.zone <= plant.n_zones:
        raise SystemExit(f"--zone must be in 1..{plant.n_zones}, got {args.zone}")
    cal_sim, cfg = simulator(env, params, args.bars, args.zone - 1, record_innovations=True)
    cal = run_case(cal_sim, args.calibration_seeds, D.drift_thresholds(plant.n_zones))
    if args.save:
        Path(args.save).mkdir(parents=True, exist_ok=True)
        np.savez_compressed(Path(args.save) / "calibration.npz", **cal)
    thr, info = thresholds_of(cal, cfg, **kw)
    result["thresholds"] = D.thresholds_to_dict(thr)
    result["thresholds_from"] = dict(info, case="calibrated", seeds=args.calibration_seeds)
    print(json.dumps({"thresholds": result["thresholds"], "from": result["thresholds_from"]}), flush=True)

    for case in args.cases:
        if case != "calibrated":
            env, params = make_env(case, args.segments)
        sets = {"calibrated": thr}
        if case in args.own_thresholds and case != "calibrated":
            own_sim, _ = simulator(env, params, args.bars, args.zone - 1, record_innovations=True)
            own_record = run_case(own_sim, args.calibration_seeds, thr)
            if args.save:
                np.savez_compressed(Path(args.save) / f"calibration_{case}.npz", **own_record)
            own, own_info = thresholds_of(own_record, cfg, **kw)
            sets["own"] = own
            result[f"thresholds_{case}"] = dict(D.thresholds_to_dict(own), **{"from": own_info})
        result["cases"][case] = evaluate(case, env, params, args, sets, "calibrated")
        print(json.dumps({case: summary({"cases": {case: result["cases"][case]}, "seeds": args.seeds})}), flush=True)
    result["summary"] = summary(result)
    result["seconds"] = round(time.time() - t_start, 1)
    print(json.dumps(result, indent=2))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
