"""The ``jam`` command line."""

from __future__ import annotations

import argparse
import json
import os
import sys

__all__ = ["main"]


def _simulate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from envs import World, WorldConfig
    from envs.render import FrameRenderer

    from .media import write_png, write_video

    overrides = json.loads(args.config) if args.config else {}
    if not isinstance(overrides, dict):
        raise SystemExit("--config must be a JSON object of WorldConfig fields")
    if args.random_layout:
        overrides["random_layout"] = True
    if args.traffic:
        from envs.config import TrafficConfig

        if "traffic" in overrides:
            raise SystemExit("give the traffic either with --traffic or inside --config, not both")
        overrides["traffic"] = TrafficConfig.preset(args.traffic)
    cfg = WorldConfig.from_dict(overrides)
    world = World(cfg, seed=args.seed)
    renderer = FrameRenderer(world, meters_per_pixel=args.meters_per_pixel)
    steps_per_frame = max(1, int(round(1.0 / (args.fps * cfg.dt))))
    n_frames = int(round(args.seconds * args.fps))

    def frames():
        for _ in tqdm(range(n_frames), desc="simulate", unit="frame", disable=args.quiet):
            world.step(steps_per_frame)
            yield renderer.render()

    if args.out:
        n = write_video(args.out, frames(), fps=args.fps)
        print(f"wrote {args.out} ({n} frames, {n * steps_per_frame * cfg.dt:.1f} simulated s)")
    else:
        for _ in frames():
            pass
    if args.picture:
        write_png(args.picture, renderer.render())
        print(f"wrote {args.picture}")
    from envs.traffic import traffic_report

    L = world.layout.config
    control = f"signalized ({L.signal_plan_resolved})" if L.signalized else "priority rules"
    print(f"layout: {L.num_arms} arms at {[round(a) for a in L.arm_angles_deg]} deg, lanes {L.lanes}, "
          f"{control}; agents spawned: {world._next_id}, contacts: {len(world.contacts)}")
    rep = traffic_report(world)
    print(f"traffic over {rep.duration_s:.0f} s: {rep.summary()}")
    if rep.duration_s < 300:
        print("  (a short run: control delay and level of service settle over 300 s or more, e.g. --seconds 600)")
    if args.traffic_json:
        from pathlib import Path

        from .datagen import _atomic_write_bytes

        _atomic_write_bytes(Path(args.traffic_json), (json.dumps(rep.to_dict(), indent=2) + "\n").encode())
        print(f"wrote {args.traffic_json}")
    return 0


def _generate(args: argparse.Namespace) -> int:
    from .datagen import generate, preset_config

    overrides = json.loads(args.config) if args.config else {}
    if not isinstance(overrides, dict):
        raise SystemExit("--config must be a JSON object of DatasetConfig fields")
    if args.seed is not None:
        overrides["seed"] = args.seed
    cfg = preset_config(args.preset, **overrides)
    man = generate(cfg, args.out, workers=args.workers, progress=not args.quiet)
    counts = {s: man["splits"][s]["instances"] for s in man["splits"]}
    print(f"wrote {args.out}: {counts}")
    if man.get("complete"):
        dropped = {s: man["splits"][s]["dropped"] for s in man["splits"]}
        print(f"target selection {cfg.target_selection!r} dropped {dropped} candidates")
    return 0


def _dataset_stats(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .stats import dataset_stats, describe_rule, write_figure

    st = dataset_stats(args.dir)
    print(f"target selection: {describe_rule(next(iter(st.values()))['selection'])}")
    for s, v in st.items():
        sel = v["selection"]
        print(f"{s:12s} {v['instances']:7d} instances, {v['layouts']} layouts; maneuvers {v['maneuver']}; "
              f"classes {v['class']}")
        print(f"{'':12s} selection {sel['rule']}: {sel['candidates']} candidates, {sel['dropped']} dropped "
              f"({sel['dropped'] / max(sel['candidates'], 1):.0%})")
        print(f"{'':12s} speed m/s p5/p50/p95 {[round(x, 2) for x in v['speed_mps']['p5_p50_p95']]}; "
              f"curvature 1/m p5/p50/p95 {[round(x, 4) for x in v['curvature_per_m']['p5_p50_p95']]}")
    if args.traffic_layouts > 0:
        from .datagen import load_manifest
        from .stats import dataset_traffic

        tr = dataset_traffic(load_manifest(args.dir), layouts=args.traffic_layouts)
        print(f"traffic of its world on {tr['layouts']} seen layouts ({tr['duration_s']:.0f} simulated s each): "
              f"median control delay {tr['median_delay_s']:.1f} s/veh, LOS {'/'.join(tr['los'])}, "
              f"{tr['standing_share']:.0%} of vehicles standing")
        for line in tr["summaries"]:
            print(f"  {line}")
        st["traffic"] = tr
    fig = Path(args.figure) if args.figure else Path(args.dir) / "stats.png"
    write_figure(st, fig)
    print(f"wrote {fig}")
    if args.json:
        print(json.dumps(st))
    return 0


def _parse_sets(pairs: list[str] | None) -> dict:
    """``--set key=value`` pairs (value parsed as JSON, else a string); dotted keys nest, and a JSON
    object merges with what earlier pairs set under the same key (as all overrides merge)."""
    from .config import deep_merge

    out: dict = {}
    for pair in pairs or []:
        key, sep, raw = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"--set {pair!r}: expected KEY=VALUE")
        try:
            val = json.loads(raw)
        except json.JSONDecodeError:
            val = raw
        d = out
        *parents, leaf = key.split(".")
        if not all(parents) or not leaf:
            raise ValueError(f"--set {pair!r}: the key {key!r} has an empty part")
        for p in parents:
            d = d.setdefault(p, {})
            if not isinstance(d, dict):
                raise ValueError(f"--set {pair!r}: {p!r} is set twice, as a value and as a group")
        if isinstance(d.get(leaf), dict):
            if not isinstance(val, dict):
                raise ValueError(f"--set {pair!r}: {leaf!r} is set twice, as a group and as a value")
            val = deep_merge(d[leaf], val)
        d[leaf] = val
    return out


def _train(args: argparse.Namespace) -> int:
    from .train import train, train_config

    cfg = train_config(args.config, args.model, **_parse_sets(args.set))
    out = args.out or f"runs/{args.model}"
    summary = train(args.data, args.model, cfg, out, device=args.device, resume=args.resume or False,
                    progress=not args.quiet)
    if int(os.environ.get("RANK", "0")) == 0:  # under torchrun, one summary
        print(json.dumps(summary))
    from .distributed import finish_distributed

    finish_distributed()  # under torchrun: every rank leaves here, together (returns otherwise)
    return 0


def _ablate(args: argparse.Namespace) -> int:
    from .ablate import VARIANTS, ablate, verdict

    def ints(flag: str, text: str) -> tuple[int, ...]:
        try:
            return tuple(int(x) for x in text.split(","))
        except ValueError as e:
            raise ValueError(f"{flag} must be comma-separated integers, got {text!r}") from e

    heads = ints("--heads", args.heads)
    seeds = ints("--seeds", args.seeds) if args.seeds is not None else None
    variants = VARIANTS if args.variants is None else tuple(v.strip() for v in args.variants.split(","))
    rep = ablate(args.data, args.out, config=args.config, overrides=_parse_sets(args.set), device=args.device,
                 split=args.split, heads=heads, variants=variants, seeds=seeds, workers=args.workers,
                 max_instances=args.max_instances, progress=not args.quiet)
    for what, ok in rep["orderings"].items():
        print(f"{verdict(ok)}: {what}")
    where = (f"pooled over seeds {args.seeds}; each seed's runs and report in {args.out}/seed<S>" if seeds
             else f"runs in {args.out}/runs")
    print(f"wrote {args.out}/ablation.md, ablation.json and figures ({where})")
    return 0


def _visualize(args: argparse.Namespace) -> int:
    from .visualize import visualize

    try:
        chosen = [int(x) for x in args.instances.split(",")] if args.instances else None
    except ValueError as e:
        raise ValueError(f"--instances must be comma-separated integers, got {args.instances!r}") from e
    summary = visualize(args.run, args.data, args.out, split=args.split, instances=chosen, count=args.count,
                        device=args.device, max_instances=args.max_instances, progress=not args.quiet)
    print(f"wrote {len(summary['figures'])} instance figures, mean_attention.png and attention.json to {args.out}")
    return 0


def _refit(args: argparse.Namespace) -> int:
    from .refit import markdown, refit_classifier

    summary = refit_classifier(args.run, args.data, args.out, epochs=args.epochs, lr=args.lr,
                               batch_size=args.batch_size, seed=args.seed, device=args.device,
                               workers=args.workers, progress=not args.quiet, target=args.target)
    print(markdown(summary), end="")
    print(f"kept epoch {summary['kept_epoch']} of {summary['epochs']} (best val {summary['select_metric']}); "
          f"wrote the run {args.out}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from .evaluate import TABLE1_METRICS, evaluate

    if args.max_k < 15:
        raise ValueError(f"--max-k must be at least 15 (Table I reads k = 1, 5, 10 and 15), got {args.max_k}")
    rep = evaluate(args.data, [m for m in args.models.split(",")], args.out, split=args.split, runs=args.runs,
                   device=args.device, batch_size=args.batch_size, workers=args.workers,
                   max_instances=args.max_instances, progress=not args.quiet, ks=tuple(range(1, args.max_k + 1)))
    w = max(len(n) for n in rep["table1"]) + 2
    print(f"Table I on {rep['split']} ({rep['instances']} instances)")
    print(" " * w + " ".join(f"{m:>13s}" for m in TABLE1_METRICS))
    for name, v in rep["table1"].items():
        print(f"{name:<{w}s}" + " ".join(f"{v[m]:13.3f}" for m in TABLE1_METRICS))
    print(f"wrote {args.out}/table1.md, table1.json, curves.json, metrics_vs_k.png")
    return 0


def _rl_config(args: argparse.Namespace):
    from agents.rl import RLConfig

    base: dict = {}
    if args.config:
        try:
            with open(args.config) as f:
                base = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"--config {args.config}: {e}") from e
        if not isinstance(base, dict):
            raise ValueError(f"--config {args.config}: must hold a JSON object of RLConfig fields")
    from .config import deep_merge

    over = _parse_sets(args.set)
    for flag, key in (("predictor", "predictor"), ("frames", "frames"), ("task", "task"), ("seed", "seed"),
                      ("collectors", "collectors"), ("backend", "backend"), ("device", "device")):
        v = getattr(args, flag, None)
        if v is not None:
            over[key] = v
    return RLConfig.from_dict(deep_merge(base, over))


def _rl_train(args: argparse.Namespace) -> int:
    from agents.rl import train

    cfg = _rl_config(args)
    last = train(cfg, args.out, resume=args.resume, progress=not args.quiet)
    print(json.dumps(last))
    return 0


def _rl_evaluate(args: argparse.Namespace) -> int:
    from agents.rl import evaluate

    rep = evaluate(args.policy, args.episodes, task=args.task, video_dir=args.video, videos=args.videos,
                   progress=not args.quiet)
    short = {k: v for k, v in rep.items() if k != "per_episode"}
    for k in ("success", "collision", "collision_vehicle", "collision_pedestrian", "offroad"):
        lo, hi = rep[f"{k}_ci95"]
        print(f"{k:22s} {rep[k]:.3f}  95% CI [{lo:.3f}, {hi:.3f}]")
    print(f"{'time_to_goal_s':22s} {rep['time_to_goal_s']}")
    if args.out:
        from pathlib import Path

        from .datagen import _atomic_write_bytes

        _atomic_write_bytes(Path(args.out), json.dumps(rep, indent=2).encode())
        print(f"wrote {args.out}")
    else:
        print(json.dumps(short))
    return 0


def _rl_experiment(args: argparse.Namespace) -> int:
    from agents.experiment import run_experiment

    seeds = tuple(int(x) for x in args.seeds.split(","))
    rep = run_experiment(args.runs, predictor=args.predictor, frames=args.frames, seeds=seeds, episodes=args.episodes,
                         task=args.task, overrides=_parse_sets(args.set), results=args.out, progress=not args.quiet)
    for arm, a in rep["arms"].items():
        print(f"{arm:12s} success {a['success']:.2f}  collision {a['collision']:.2f}  ({a['episodes']} episodes)")
    print(f"wrote {args.out}/rl.md, rl.json and rl_curves.png")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from envs.config import TRAFFIC_PRESETS

    p = argparse.ArgumentParser(prog="jam", description="intersection-jam: simulator and MHA-JAM predictor")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("simulate", help="simulate an episode and record a top-down video and/or picture")
    s.add_argument("--out", help="video file (.mp4 or .gif)")
    s.add_argument("--picture", help="PNG of the last frame")
    s.add_argument("--seconds", type=float, default=30.0, help="simulated seconds after warm-up")
    s.add_argument("--fps", type=float, default=10.0)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--random-layout", action="store_true", help="draw the junction layout from the seed")
    s.add_argument("--meters-per-pixel", type=float, default=0.25)
    s.add_argument("--config", help='JSON object of WorldConfig fields, e.g. \'{"traffic": {"max_vehicles": 30}}\'')
    s.add_argument("--traffic", choices=tuple(TRAFFIC_PRESETS), help="a traffic preset (default: the config's)")
    s.add_argument("--traffic-json", help="write the traffic figures (throughput, delay, LOS, ...) to this JSON file")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=_simulate)
    g = sub.add_parser("generate", help="generate a prediction dataset from rollouts (resumable)")
    g.add_argument("--preset", default="default", help="small, default or nuscenes")
    g.add_argument("--out", required=True, help="dataset folder")
    g.add_argument("--workers", type=int, default=None, help="worker processes (default: one per usable core)")
    g.add_argument("--seed", type=int, default=None)
    g.add_argument("--config", help="JSON object of DatasetConfig fields overriding the preset")
    g.add_argument("--quiet", action="store_true")
    g.set_defaults(func=_generate)
    d = sub.add_parser("dataset", help="inspect a generated dataset")
    dsub = d.add_subparsers(dest="dataset_command", required=True)
    st = dsub.add_parser("stats", help="counts by split, maneuver and class; speed and curvature; a figure")
    st.add_argument("dir")
    st.add_argument("--figure", help="PNG to write (default: DIR/stats.png)")
    st.add_argument("--json", action="store_true", help="also print the statistics as JSON")
    st.add_argument("--traffic-layouts", type=int, default=4, metavar="N",
                    help="also simulate the dataset's world on its first N seen layouts and report the traffic "
                    "(throughput, control delay, level of service, share standing); 0: skip (default 4)")
    st.set_defaults(func=_dataset_stats)
    t = sub.add_parser("train", help="train a predictor (MTP, Multipath, CoverNet, ...) on a generated dataset")
    t.add_argument("--data", required=True, help="dataset folder (from `jam generate`)")
    t.add_argument("--model", required=True, help="mha-jam (and its variants mha-a, mha-m, mha-sam, mha-jah, "
                   "mha-jam-offroad), mtp, multipath or covernet")
    t.add_argument("--config", default="default",
                   help="training preset (default, tiny, quick, paper) or a JSON file")
    t.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a TrainConfig field (JSON value; dotted keys nest: model.modes=8; a nested "
                   "setting merges into the preset's, e.g. --config paper --set raster.fade_history=false)")
    t.add_argument("--out", help="run folder (default: runs/MODEL)")
    t.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto")
    t.add_argument("--resume", nargs="?", const=True, metavar="CHECKPOINT",
                   help="continue from OUT/last.pt (or the given checkpoint)")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(func=_train)
    e = sub.add_parser("evaluate", help="Table I (nuScenes metrics) for baselines and trained runs on one split")
    e.add_argument("--data", required=True, help="dataset folder")
    e.add_argument("--split", default="test", help="train, val, test or test_unseen")
    e.add_argument("--models", default="cv,oracle", help="comma-separated: cv, oracle, run names under --runs, "
                   "or run folders")
    e.add_argument("--runs", default="runs", help="where bare run names are looked up (default: runs/)")
    e.add_argument("--out", default="results", help="report folder")
    e.add_argument("--device", default="cpu")
    e.add_argument("--batch-size", type=int, default=64)
    e.add_argument("--workers", type=int, default=2, help="DataLoader worker processes")
    e.add_argument("--max-instances", type=int, default=0, help="evaluate the first N instances only (0: all)")
    e.add_argument("--max-k", type=int, default=15, help="the curves' largest k (curves.json, metrics_vs_k.png: "
                   "k = 1..K; at least 15), e.g. 20 for a model of L = 20 modes")
    e.add_argument("--quiet", action="store_true")
    e.set_defaults(func=_evaluate)
    a = sub.add_parser("ablate", help="the paper's ablations of MHA-JAM (variants and the number of heads): "
                       "train (resumable), evaluate, ablation.md/json and figures")
    a.add_argument("--data", required=True, help="dataset folder")
    a.add_argument("--out", required=True, help="report folder (runs go to OUT/runs, with --seeds to "
                   "OUT/seed<S>/runs; a half-done sweep resumes)")
    a.add_argument("--config", default="default", help="training preset or JSON file, as jam train")
    a.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a TrainConfig field, as jam train")
    a.add_argument("--heads", default="1,4,8,12,16,20", help="the L of the heads sweep (16 alone: no sweep)")
    a.add_argument("--variants", default=None, help="the variants trained, comma-separated, mha-jam among them "
                   "(default: all six, mha-a, mha-m, mha-sam, mha-jah, mha-jam, mha-jam-offroad)")
    a.add_argument("--seeds", default=None, help="e.g. 0,1,2: the whole ablation once per seed, into OUT/seed<S>, "
                   "pooled in OUT/ablation.md (means, sds, seed-by-seed differences); without it, one run "
                   "per variant at the config's seed")
    a.add_argument("--split", default="test", help="the split evaluated")
    a.add_argument("--device", default="cpu")
    a.add_argument("--workers", type=int, default=2, help="DataLoader worker processes of the evaluation")
    a.add_argument("--max-instances", type=int, default=0, help="evaluate the first N instances only (0: all)")
    a.add_argument("--quiet", action="store_true")
    a.set_defaults(func=_ablate)
    v = sub.add_parser("visualize", help="MHA-JAM's attention: the top-5 predictions beside each mode's attention "
                       "map (the paper's Fig. 5) and the mean attention per maneuver (Fig. 6)")
    v.add_argument("--run", required=True, help="run folder of an MHA-JAM model (or a variant)")
    v.add_argument("--data", required=True, help="dataset folder")
    v.add_argument("--out", required=True, help="folder for the figures")
    v.add_argument("--split", default="test")
    v.add_argument("--instances", help="comma-separated instance indices to draw (default: --count chosen over "
                   "the maneuvers)")
    v.add_argument("--count", type=int, default=4)
    v.add_argument("--max-instances", type=int, default=0, help="mean maps over the first N instances (0: all)")
    v.add_argument("--device", default="cpu")
    v.add_argument("--quiet", action="store_true")
    v.set_defaults(func=_visualize)
    f = sub.add_parser("refit-classifier", help="fit a trained MHA-JAM's (or MTP's) mode classifier again, alone, "
                       "on the frozen model (its own L_cl; the epoch of best val select metric is kept)")
    f.add_argument("--run", required=True, help="run folder of an MHA-JAM model (or a variant) or of MTP; its best.pt")
    f.add_argument("--data", required=True, help="the dataset the run was trained on")
    f.add_argument("--out", required=True, help="new run folder (must not exist or be empty)")
    f.add_argument("--epochs", type=int, default=80)
    f.add_argument("--lr", type=float, default=1e-3, help="Adam's learning rate (cosine to 0 over the epochs)")
    f.add_argument("--batch-size", type=int, default=256)
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--device", default="cpu")
    f.add_argument("--workers", type=int, default=2, help="DataLoader worker processes of the context pass")
    f.add_argument("--target", default="run", help="the mode the classifier learns to name: run (the run's own "
                   "L_cl target, default), nll (least summed NLL), ade or fde (least average or final displacement)")
    f.add_argument("--quiet", action="store_true")
    f.set_defaults(func=_refit)
    r = sub.add_parser("rl", help="the PPO ego policy with or without the predictor feature")
    rsub = r.add_subparsers(dest="rl_command", required=True)
    rt = rsub.add_parser("train", help="train a PPO ego policy (TorchRL Collector, GAE, ClipPPOLoss)")
    rt.add_argument("--predictor", help="predictor run folder (or cv) served as the forecast feature, or none")
    rt.add_argument("--frames", type=int, help="environment frames to train for")
    rt.add_argument("--task", help="unprotected-left (default), permitted-left or default")
    rt.add_argument("--out", required=True, help="run folder, e.g. runs/rl-NAME")
    rt.add_argument("--seed", type=int)
    rt.add_argument("--collectors", type=int, help="collector processes (TorchRL multi-process collection)")
    rt.add_argument("--backend", help="auto, direct, process or ray")
    rt.add_argument("--device", help="where the policy trains (cpu, cuda)")
    rt.add_argument("--config", help="a JSON file of RLConfig fields")
    rt.add_argument("--set", action="append", metavar="KEY=VALUE", help="override an RLConfig field (JSON value)")
    rt.add_argument("--resume", action="store_true", help="continue OUT/last.pt exactly where it stopped")
    rt.add_argument("--quiet", action="store_true")
    rt.set_defaults(func=_rl_train)
    re_ = rsub.add_parser("evaluate", help="success and collision rates over fixed evaluation seeds")
    re_.add_argument("--policy", required=True, help="an RL run folder, or rule-based (the scripted driver model)")
    re_.add_argument("--episodes", type=int, default=100)
    re_.add_argument("--task", help="the task (rule-based: which; a run: checked against its own)")
    re_.add_argument("--video", help="folder for MP4s of the first episodes, forecasts drawn in")
    re_.add_argument("--videos", type=int, default=2, help="how many episodes to record")
    re_.add_argument("--out", help="write the report as JSON here")
    re_.add_argument("--quiet", action="store_true")
    re_.set_defaults(func=_rl_evaluate)
    rx = rsub.add_parser("experiment", help="rule-based vs PPO vs PPO + feature at equal frames, over seeds")
    rx.add_argument("--predictor", required=True, help="the feature's predictor run folder")
    rx.add_argument("--frames", type=int, default=100_000)
    rx.add_argument("--seeds", default="0,1,2")
    rx.add_argument("--episodes", type=int, default=100)
    rx.add_argument("--task", default="unprotected-left")
    rx.add_argument("--runs", default="runs/rl", help="where the runs go (resumed when there)")
    rx.add_argument("--out", default="results", help="where rl.md, rl.json and rl_curves.png go")
    rx.add_argument("--set", action="append", metavar="KEY=VALUE", help="an RLConfig field for every PPO run")
    rx.add_argument("--quiet", action="store_true")
    rx.set_defaults(func=_rl_experiment)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        from .malloc import tune_malloc

        tune_malloc()  # this process's tensors reuse freed heap memory (training/malloc.py)
        return args.func(args)
    except ValueError as e:  # configuration and dataset errors: one clear line, no traceback
        print(f"jam {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
