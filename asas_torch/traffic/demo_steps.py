"""``asas demo`` step: the sled test and a figure 5-7 style replay."""

from __future__ import annotations


def sled_test_replay(ctx) -> None:
    """Run the sled test (N = 20, and N = 100 unless quick), replay simulated
    CSA drives on the Lafarge prior with N = 32 (figure 5-7), and keep the
    trained model in ``ctx.results["traffic_model"]``.

    Writes under ``ctx.out / "traffic"``: ``sled_transcript.txt``,
    ``sled_slip_vs_slope.png``, ``simulator_curves.png``, the replay's
    ``thresholds.csv`` and ``thresholds_<terrain>.png`` /
    ``slip_vs_slope_<terrain>.png``, the drive logs and ``model.txt``.
    """
    from asas_torch.traffic.logs import write_log
    from asas_torch.traffic.replay import replay, write_history
    from asas_torch.traffic.simulate import csa_log, lafarge_log
    from asas_torch.traffic.sled import lafarge_prior, run_sled_test
    from asas_torch.viz.traffic import plot_simulator_curves, plot_slip_vs_slope, plot_thresholds

    out = ctx.out / "traffic"
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, object] = {}
    texts = []
    for n in (20,) if ctx.quick else (20, 100):
        res = run_sled_test(queue_size=n, seed=ctx.seed)
        texts.append(res.transcript)
        if n == 20:
            last = res.steps[-1]
            paths["sled_plot"] = plot_slip_vs_slope(
                res.model, "sand", out / "sled_slip_vs_slope.png", mark=(last.pitch, last.slip)
            )
    transcript = "\n".join(texts)
    (out / "sled_transcript.txt").write_text(transcript + "\n")
    paths["sled_transcript"] = out / "sled_transcript.txt"
    for line in transcript.splitlines():
        print(f"    {line}")
    paths["simulator_curves"] = plot_simulator_curves(out / "simulator_curves.png", seed=ctx.seed)

    # Figure 5-7: a prior learned at Lafarge adapts to the CSA Mars Yard.
    paths["lafarge_log"] = write_log(out / "lafarge_log.csv", lafarge_log())
    drives = csa_log(seed=ctx.seed + 1, n_drives=2 if ctx.quick else 6)
    paths["csa_log"] = write_log(out / "csa_log.csv", drives)
    model = lafarge_prior(32)
    before = {t: model.thresholds(t) for t in model.terrains}
    history = replay(model, drives)
    paths["thresholds_csv"] = write_history(history, out / "thresholds.csv")
    for name in model.terrains:
        paths[f"thresholds_{name}"] = plot_thresholds(history, name, out / f"thresholds_{name}.png")
        paths[f"slip_vs_slope_{name}"] = plot_slip_vs_slope(model, name, out / f"slip_vs_slope_{name}.png")
        after = model.thresholds(name)
        print(f"    N = 32 replay of {len(drives['pitch'])} CSA readings: {name} L2M {before[name][0]} -> {after[0]}, "
              f"M2H {before[name][1]} -> {after[1]}")
    model.save(out / "model.txt")
    model.close()
    paths["model"] = out / "model.txt"
    ctx.results["traffic"] = paths
    ctx.results["traffic_model"] = model
