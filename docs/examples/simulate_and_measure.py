"""Simulate the two-layer controller and compute the paper's measures."""

import ocbounce
from ocbounce.results import metrics

trial = ocbounce.simulate(gravity="g7", impacts=120, seed=1)
print(trial.status, f"{trial.steps_per_second:,.0f} steps/s")
print(trial.impacts[["time", "period", "height_error", "racket_velocity"]].head())

m = trial.metrics(drop_first=6)  # HE, T, V/HE (and Eq 13), AC-1, RA, AP
print({k: round(float(v), 3) for k, v in m.items()})

# the same measures on plain arrays (e.g. a user's recorded data)
d = trial.impacts.iloc[6:]
he = d["height_error"].to_numpy()
print("V/HE:", metrics.vhe_gain(he[:-1], d["racket_velocity"].to_numpy()[1:]))
print("AC-1:", metrics.lag1_autocorrelation(he))

# a perturbation the paper leaves for future work: +0.3 m/s to the ball after impact 60
pert = ocbounce.simulate(gravity="g7", impacts=70, seed=1, perturbations={60: 0.3})
print("HE around the perturbation (mm):",
      (1e3 * pert.impacts.height_error.iloc[58:64]).round(1).tolist())

# the trial as an xarray Dataset (dims impact and time, units on every variable), and saved
# to disk (impact table as CSV or parquet; Trial.load reads either back)
ds = trial.to_xarray()
print(ds.height_error.attrs, ds.r.sel(time=slice(10.0, 10.01)).values)
trial.save("results/trial_g7", table="csv")

# one line about the trial, and a figure of its first cycles (units on every axis)
print(trial)
fig = trial.plot(time_range=(0, 5), path="results/trial_g7_first_cycles.png")
print([ax.get_ylabel() for ax in fig.axes])
