"""The pipeline advisor: recommended station speeds for the next hour from the recent historian and
the delivery schedule, and the steady dispatch an operator checks them against.

    .venv/bin/python examples/05_pipeline_advisor.py

Uses the shipped models learned from the historians, one per line-up (models/pipeline and the
line-ups with NB or SF stopped; `koopoc train pipeline` rebuilds them): the advice plans on the one
for the line-up in force. The "recent historian" here is synthesized; point `historian` at your own export.
Advisory only: nothing is sent to any control system.
"""
from pathlib import Path

import pandas as pd
from _common import size

import koopoc as kp
from koopoc.pipeline import advise

MODELS = [Path(__file__).resolve().parent.parent / "models" / name
          for name in ("pipeline", "pipeline-without-NB", "pipeline-without-SF")]
out = Path("runs") / "advice"
out.mkdir(parents=True, exist_ok=True)

# the last hours of the line as its historian recorded them (noise, dropouts, repeated rows...)
record = kp.pipeline.synthesize(hours=size(3.0, 1.0), seed=7, trips_per_day=0.0)
historian = record.write(out / "recent.csv")
now = pd.Timestamp(record.clean["time"].iloc[-1])

# the schedule: what holds now, and a change in 20 minutes
schedule = out / "schedule.csv"
schedule.write_text(f"time,flow\n{(now - pd.Timedelta('2h')).isoformat()},850\n"
                    f"{(now + pd.Timedelta('20min')).isoformat()},950\n")

advice = advise(MODELS, historian, schedule, horizon=size(60, 20))
print(f"advice as of {advice.as_of} on {Path(advice.model_folder).name}; the model says the line carries at most "
      f"{advice.capacity:.0f} m3/h now")
print("\n".join(advice.table().splitlines()[:8]))
print("written:", ", ".join(str(p) for p in advice.save(out)))

# what the steady dispatch says about the new target, beside the operators' common frequency
line = kp.pipeline.Pipeline()
best, rule = kp.pipeline.dispatch.optimal(line, 950.0), kp.pipeline.dispatch.common_frequency(line, 950.0)
print(f"950 m3/h: cheapest line-up {dict(zip([s.name for s in line.stations], best.f.round(1).tolist()))} at "
      f"{best.power:.0f} kW; one common speed {rule.f[0]:.2f} Hz at {rule.power:.0f} kW")
