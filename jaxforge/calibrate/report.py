"""The calibration's report figure: predicted vs logged temperatures, residuals over the line and over time."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def report_figure(result, bars, path, validation=None) -> Path:
    """Four panels: parity of pyrometer readings and exit temperatures (base line grey where given by
    ``validation``), residuals over the position along the line (each pyrometer), residuals over line time,
    and held-out exit errors per piece (fitted vs base) when ``validation`` is given."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pred = result.prediction
    m = np.asarray(pred.compare)
    seen, logged = np.asarray(pred.pyrometer)[m], np.asarray(bars.reading)[m]
    pyro_index = np.broadcast_to(np.arange(m.shape[-1]), m.shape)[m]
    t = np.broadcast_to(np.asarray(bars.time)[..., None], m.shape)[m]
    me = np.asarray(bars.has_exit) & np.asarray(pred.sheared)
    fig, ax = plt.subplots(2, 2, figsize=(12, 8.5))
    a = ax[0, 0]
    a.plot(logged, seen, ",", color="tab:blue", alpha=0.4, label="pyrometers")
    a.plot(np.asarray(bars.exit)[me], np.asarray(pred.exit)[me], ".", color="tab:red", ms=3, label="exit (pieces)")
    lo, hi = np.nanmin(logged), np.nanmax(logged)
    a.plot([lo, hi], [lo, hi], "k-", lw=0.8)
    a.set(xlabel="logged, C", ylabel="fitted twin, C", title=f"parity ({bars.n_bars} bars, {m.sum()} readings)")
    a.legend(loc="upper left")
    res = seen - logged
    a = ax[0, 1]
    n_p = m.shape[-1]
    data = [res[pyro_index == j] for j in range(n_p)]
    a.boxplot(data, showfliers=False)
    a.axhline(0, color="k", lw=0.8)
    a.set(xlabel="pyrometer (along the line)", ylabel="twin - log, K", title="residuals over the line")
    a = ax[1, 0]
    a.plot(t, res, ",", color="tab:blue", alpha=0.4)
    a.axhline(0, color="k", lw=0.8)
    a.set(xlabel="line time, s", ylabel="twin - log, K", title="residuals over time")
    a.set_ylim(-15, 15)
    a = ax[1, 1]
    if validation is not None:
        vb = validation["bars"]
        for name, color in (("base", "0.6"), ("fitted", "tab:green")):
            p = validation[name]
            mv = np.asarray(vb.has_exit) & np.asarray(p.sheared)
            err = (np.asarray(p.exit) - np.asarray(vb.exit))[mv]
            a.hist(err, bins=40, color=color, alpha=0.7,
                   label=f"{name} twin: RMS {np.sqrt(np.mean(err ** 2)):.2f} K ({err.size} pieces)")
        a.set(xlabel="predicted - logged exit temperature, K", ylabel="pieces",
              title=f"held-out bars ({vb.n_bars}): exit temperature prediction")
        a.legend()
    else:
        names = list(result.names)
        a.barh(names, (result.estimate / result.base - 1) * 100, xerr=result.std / np.abs(result.base) * 200,
               color="tab:green")
        a.set(xlabel="fitted vs base, % (bars: 2 standard deviations)", title="the fit")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
