"""Write the sample record shipped with diffdem (src/diffdem/data/sample_drop_record.csv.gz).

The record is made by diffdem.calibrate.drop.synthetic (scipy solve_ivp of the Hertz-Tsuji contact,
independent of diffdem's integrator): the paper's drop (ceramic ball r = 3 mm, h = 10 mm onto
bearing steel), e_n = 0.68 with tension allowed, 4 impacts, sampled at 250 kHz with a random
phase, 20 ms recorded before the release, sensor offset 0.42 N, white noise sigma 0.15 N, seed
2015. Run: python calibration/drop_test/make_sample.py
"""

from pathlib import Path

from diffdem.calibrate.drop.synthetic import SyntheticDrop, make_record, write_csv

SAMPLE = SyntheticDrop(restitution=0.68, radius=3.0e-3, drop_height=0.010, tension="allow",
                       impacts=4, sample_rate=250e3, noise=0.15, offset=0.42, pre_release=0.020,
                       post=0.005)
SEED = 2015

if __name__ == "__main__":
    out = Path(__file__).resolve().parents[2] / "src" / "diffdem" / "data"
    time, force, truth = make_record(SAMPLE, seed=SEED)
    path = out / "sample_drop_record.csv.gz"
    write_csv(path, time, force, digits=4)
    print(f"wrote {path} ({path.stat().st_size / 1e3:.0f} kB, {time.size} samples); "
          f"impacts at {[round(t, 6) for t in truth['impact_time']]} s")
