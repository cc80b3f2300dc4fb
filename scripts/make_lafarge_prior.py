"""Make the shipped "Lafarge" prior and the simulator figures.

Writes ``checkpoints/lafarge_prior.txt`` (the simulated Lafarge campaign
ingested with N = 20: sand L2M 19 and M2H 21, as in the thesis's sled test),
``docs/img/traffic_simulator_curves.png`` and ``docs/img/traffic_sled_n20.png``.

Usage:
    python scripts/make_lafarge_prior.py [--root PROJECT_ROOT]
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", default=str(Path(__file__).resolve().parents[1]), help="project root")
    args = ap.parse_args(argv)
    root = Path(args.root)
    from asas_torch.traffic.simulate import LAFARGE_SEED, simulator_curves
    from asas_torch.traffic.sled import lafarge_prior, run_sled_test
    from asas_torch.viz.traffic import plot_simulator_curves, plot_slip_vs_slope

    prior = lafarge_prior(20)
    assert prior.thresholds("sand") == (19, 21), prior.thresholds("sand")
    path = prior.save(root / "checkpoints" / "lafarge_prior.txt", bind=False)
    print(f"{path}: seed {LAFARGE_SEED}, N = 20, {prior.n_samples()} samples; "
          + ", ".join(f"{t} L2M/M2H {prior.thresholds(t)}" for t in prior.terrains))
    print(plot_simulator_curves(root / "docs" / "img" / "traffic_simulator_curves.png", *simulator_curves()))
    res = run_sled_test(prior=prior)
    last = res.steps[-1]
    print(plot_slip_vs_slope(res.model, "sand", root / "docs" / "img" / "traffic_sled_n20.png", mark=(last.pitch, last.slip)))
    print(res.transcript)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
