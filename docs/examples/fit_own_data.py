"""Fit the model's noise to a recording of one's own (here a synthetic one, so the answer is
known: n_vel = 0.05 m/s, while the formulation's default is 0.08 m/s)."""

import ocbounce
from ocbounce.studies.fitting import fit_data

# a "lab recording": 300 impacts at g7, in the lab's own column names
trial = ocbounce.simulate(gravity="g7", impacts=300, seed=12, n_vel=0.05,
                          record_series=False)
lab = trial.impacts.iloc[6:][["time", "apex", "racket_velocity"]]
lab.columns = ["t_imp", "peak_height", "paddle_velocity"]
lab.to_csv("impacts.csv", index=False)

# map the lab's columns onto the package's names and fit n_vel, with 95 % bootstrap intervals
res = fit_data("impacts.csv", ["n_vel"], gravity="g7", bootstrap=50, seed=0,
               columns={"impact_time": "t_imp", "apex": "peak_height",
                        "racket_velocity": "paddle_velocity"})
print(res)
print(res.table.to_string(index=False))
print(res.measures[["measure", "unit", "data", "data_bootstrap_sd", "model"]]
      .round(3).to_string(index=False))
row = res.table.iloc[0]
print("the known n_vel = 0.05 m/s lies in the interval:", row.ci_low <= 0.05 <= row.ci_high)
