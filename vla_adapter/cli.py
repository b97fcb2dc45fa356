"""The ``vla-adapter`` command. Subcommands: ``train``, ``heads``, ``generate`` (scripted demos), ``eval``,
``serve``, ``bench``, ``version``."""

from __future__ import annotations

import argparse
import dataclasses
import sys

# Bad input of any command (settings, paths, a port in use, a missing optional package): one line, exit status 2.
USER_ERRORS = (ValueError, KeyError, OSError, ImportError)


def _heads(args) -> int:
    from vla_adapter.heads import HEADS

    for name, cls in HEADS.items():
        fields = [
            f
            for f in dataclasses.fields(cls.config_class)
            if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        ]
        defaults = {f.name: f.default if f.default is not dataclasses.MISSING else f.default_factory() for f in fields}
        summary = (sys.modules[cls.__module__].__doc__ or cls.__name__).strip().splitlines()[0]
        print(f"{name}: {summary}")
        print(f"  default steps: {defaults['num_steps']}")
        if args.verbose:
            for key, value in defaults.items():
                print(f"    {key} = {value!r}")
    return 0


def _generate(args) -> int:
    from vla_adapter.data.generate import generate

    tasks = _int_list(args.tasks, "--tasks")
    gen = generate(
        args.suite, args.episodes_per_task, args.out, tasks=tasks, resolution=args.resolution, seed=args.seed,
        noise=args.noise, max_attempts=args.max_attempts, fast_render=args.fast_render, multimodal=args.multimodal,
        cameras=[f"observation.images.{c}" for c in args.cameras.split(",") if c] if args.cameras else None,
    )  # fmt: skip
    for task, rec in gen["tasks"].items():
        print(
            f"task {task}: expert success {rec['successes']}/{rec['attempts']}, kept {rec.get('kept_episodes', 0)} "
            f"episodes / {rec.get('kept_frames', 0)} frames, {rec['time_s']:.1f} s"
        )
    print(f"wrote {args.out} ({gen['total_episodes']} episodes, {gen['total_frames']} frames)")
    return 0


def _int_list(text: str | None, flag: str) -> list[int] | None:
    if not text:
        return None
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ValueError(f"{flag} must be comma-separated integers, got {text!r}") from None


def _render(args) -> bool | None:
    """--full-render given: False (MSAA/shadows on); else None = as the checkpoint's training data."""
    return False if args.full_render else None


def _eval(args) -> int:
    from pathlib import Path

    tasks, steps = _int_list(args.tasks, "--tasks"), _int_list(args.steps, "--steps")
    if (args.checkpoint is None) == (args.policy_server is None):
        raise ValueError("give one of --checkpoint and --policy-server")
    if args.checkpoint is not None and not Path(args.checkpoint).is_dir():
        from vla_adapter.hub import looks_like_hub_id

        if not looks_like_hub_id(args.checkpoint):
            raise FileNotFoundError(f"checkpoint directory {args.checkpoint!r} does not exist")
    from vla_adapter.evaluate import evaluate, parse_eval_suite
    from vla_adapter.learning_curve import run_checkpoints
    from vla_adapter.results import summarize, write_tables

    parse_eval_suite(args.suite, tasks)  # unknown suite / task: before the policy loads
    run = args.policy_server is None and Path(args.checkpoint).is_dir()
    if run and not (Path(args.checkpoint) / "config.json").is_file() and run_checkpoints(args.checkpoint):
        return _eval_run(args, tasks, steps)
    evaluate(args.checkpoint, args.suite, _eval_config(args, tasks, steps, args.out), policy_server=args.policy_server)
    rows = summarize(args.out)
    md, csv_path = write_tables(rows, args.out)
    print(md.read_text(), end="")
    print(f"wrote {Path(args.out) / 'episodes.jsonl'}, {md}, {csv_path}")
    return 0


def _eval_config(args, tasks, steps, out):
    from vla_adapter.evaluate import EvalConfig

    return EvalConfig(
        tasks=tasks, episodes_per_task=args.episodes_per_task, steps=steps or [], out_dir=out, seed=args.seed,
        first_episode=args.first_episode, max_steps=args.max_steps, resolution=args.resolution,
        fast_render=_render(args), video=args.video, device=args.device, trust_remote_code=args.trust_remote_code,
    )  # fmt: skip


def _eval_run(args, tasks, steps) -> int:
    """Every checkpoint of a run on the same episodes: the learning curve (see learning_curve.py)."""
    from pathlib import Path

    from vla_adapter.evaluate import evaluate
    from vla_adapter.learning_curve import run_checkpoints, write_curve
    from vla_adapter.results import summarize

    rows = []
    for train_step, policy_dir in run_checkpoints(args.checkpoint):
        out = Path(args.out) / f"step-{train_step:06d}"
        print(f"checkpoint step {train_step}: {policy_dir}")
        evaluate(policy_dir, args.suite, _eval_config(args, tasks, steps, out))
        rows += [{**r, "train_step": train_step} for r in summarize(out)]
    md, csv_path, png = write_curve(rows, args.out)
    print(md.read_text(), end="")
    print(f"wrote {md}, {csv_path}, {png}")
    return 0


def _eval_matrix(args) -> int:
    from vla_adapter.matrix import check_heads, check_suites, preset, run_matrix

    cfg = preset(args.preset)
    if args.workers is not None:
        if args.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {args.workers}")
        cfg.workers = args.workers
    if args.heads:
        cfg.heads = check_heads(args.heads.split(","))
    if args.suites:
        cfg.run_suites = check_suites(cfg, args.suites.split(","))
    out = args.out or ("eval/results" if args.preset == "full" else f"eval/results/{args.preset}")
    runs = args.runs or ("outputs/eval_matrix" if args.preset == "full" else f"outputs/eval_matrix_{args.preset}")
    run_matrix(cfg, out, runs=runs)
    return 0


def _serve(args) -> int:
    from vla_adapter.serve import serve

    serve(args.checkpoint, host=args.host, port=args.port, num_steps=args.num_steps, device=args.device,
          trust_remote_code=args.trust_remote_code, ready=lambda line: print(line, flush=True))  # fmt: skip
    return 0


def _bench(args) -> int:
    from vla_adapter.bench import main as bench_main

    return bench_main(args)


def _version(_args) -> int:
    from vla_adapter import __version__

    print(__version__)
    return 0


def _train(argv: list[str]) -> int:
    """``vla-adapter train [--head H] [recipe flags] [key=value ...]``: what the recipes run, for a plain
    ``pip install`` (``accelerate launch -m vla_adapter.cli train ...`` for several processes)."""
    from vla_adapter.recipes import main as recipe_main

    return recipe_main(head="flow_inn", argv=argv, description="vla-adapter train: the recipes' trainer")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["train"]:  # the recipes' own parser takes everything after it (--help lists every field)
        return _train(argv[1:])
    parser = argparse.ArgumentParser(prog="vla-adapter", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("train", help="train a policy as the recipes do (--head, --preset, key=value; --help: fields)")
    p = sub.add_parser("heads", help="list the registered action heads and their options")
    p.add_argument("-v", "--verbose", action="store_true", help="print every option with its default")
    p.set_defaults(func=_heads)
    p = sub.add_parser("generate", help="write scripted demonstrations (LIBERO, Meta-World) as a LeRobot dataset")
    p.add_argument("--suite", required=True, help="a LIBERO suite (libero_object) or metaworld:<task>[,<task>...]")
    p.add_argument("--episodes-per-task", type=int, required=True, help="successful episodes to keep per task")
    p.add_argument("--out", required=True, help="dataset folder; an existing one is continued (resumable)")
    p.add_argument("--tasks", default=None, help="comma-separated task ids (default: all tasks of the suite)")
    p.add_argument("--resolution", type=int, default=128, help="camera images are RxR (Meta-World: 0 = no camera)")
    p.add_argument("--seed", type=int, default=0, help="LIBERO: first init state; Meta-World: episode seeds")
    p.add_argument("--noise", type=float, default=0.0, help="std of expert action noise (LIBERO: executed only)")
    p.add_argument("--max-attempts", type=int, default=None, help="attempts per task (default 3 * episodes + 5)")
    p.add_argument("--fast-render", action="store_true", help="no MSAA/shadows/reflections: faster, pixels differ")
    p.add_argument("--cameras", default=None, help="LIBERO: cameras to store, e.g. image (default: image,wrist_image)")
    p.add_argument(
        "--multimodal",
        action="store_true",
        help="experts with two strategies (metaworld:reach-around-v3) show each start both ways (else the first)",
    )
    p.set_defaults(func=_generate)
    p = sub.add_parser("eval", help="closed-loop success and latency of a checkpoint at several step counts")
    p.add_argument(
        "--checkpoint", default=None,
        help="a folder written by VLAPolicy.save_pretrained, or a run's checkpoints/ (every step: a learning curve)",
    )  # fmt: skip
    p.add_argument(
        "--policy-server", default=None,
        help="instead of --checkpoint: a served policy (ws://host:port, vla-adapter serve) run through the same loop",
    )  # fmt: skip
    p.add_argument("--suite", required=True, help="a LIBERO suite (libero_object) or metaworld:<task>[,<task>...]")
    p.add_argument("--tasks", default=None, help="comma-separated task ids (default: all tasks of the suite)")
    p.add_argument("--episodes-per-task", type=int, required=True, help="episodes per task and step count")
    p.add_argument("--steps", default="1,2,4,10", help="comma-separated inference step counts")
    p.add_argument("--out", required=True, help="results folder; an existing one is continued (resumable)")
    p.add_argument(
        "--resolution",
        type=int,
        default=None,
        help="camera images are RxR (default: the checkpoint's training data, 64 if unrecorded)",
    )
    p.add_argument(
        "--full-render",
        action="store_true",
        help="MSAA/shadows on (default: as the checkpoint's training data was rendered, fast if unrecorded)",
    )
    p.add_argument("--seed", type=int, default=0, help="Meta-World positions and the heads' noise")
    p.add_argument("--max-steps", type=int, default=None, help="override the suite's max steps per episode")
    p.add_argument(
        "--first-episode",
        type=int,
        default=0,
        help="start at this init state / position (e.g. past those a generated training set used)",
    )
    p.add_argument("--video", action="store_true", help="also write an MP4 per episode (cameras side by side)")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument(
        "--trust-remote-code", action="store_true", help="let the checkpoint's backbone run its own Python (read it)"
    )
    p.set_defaults(func=_eval)
    p = sub.add_parser("serve", help="serve a checkpoint over openpi's websocket protocol (for robots, sim loops)")
    p.add_argument("--checkpoint", required=True, help="a folder written by VLAPolicy.save_pretrained, or a hub id")
    p.add_argument("--host", default="0.0.0.0", help="address to listen on")
    p.add_argument("--port", type=int, default=8000, help="port to listen on (0: any free port, printed)")
    p.add_argument("--num-steps", type=int, default=None, help="inference steps (default: the head's)")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument(
        "--trust-remote-code", action="store_true", help="let the checkpoint's backbone run its own Python (read it)"
    )
    p.set_defaults(func=_serve)
    p = sub.add_parser("eval-matrix", help="make eval: train (or reuse) every head, evaluate at each step count")
    p.add_argument("--preset", default="full", help="full (make eval), quick (small) or multimodal (two-strategy "
                   "demonstrations: make eval-multimodal)")  # fmt: skip
    p.add_argument("--out", default=None, help="results folder (default eval/results; other presets: "
                   "eval/results/<preset>)")  # fmt: skip
    p.add_argument(
        "--runs",
        default=None,
        help="checkpoints, reused / resumed when present (default "
        "outputs/eval_matrix; other presets: outputs/eval_matrix_<preset>)",
    )
    p.add_argument("--workers", type=int, default=None, help="jobs at once, one thread each (default 2)")
    p.add_argument("--heads", default=None, help="comma-separated heads to train and evaluate (default: all)")
    p.add_argument("--suites", default=None, help="comma-separated suites to train and evaluate (default: all; "
                   "the summary keeps the others' results)")  # fmt: skip
    p.set_defaults(func=_eval_matrix)
    p = sub.add_parser("bench", help="per-chunk latency of each head at each step count behind one backbone")
    p.add_argument("--steps", default="1,2,4,10", help="comma-separated step counts")
    p.add_argument("--repeats", type=int, default=20, help="timed calls per measurement (medians reported)")
    p.add_argument("--warmup", type=int, default=3, help="untimed calls first")
    p.add_argument("--batch", type=int, default=1, help="observations per chunk")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--out", default=None, help="also write the figures as JSON here")
    p.set_defaults(func=_bench)
    sub.add_parser("version", help="print the package version").set_defaults(func=_version)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except USER_ERRORS as e:
        message = e.args[0] if isinstance(e, KeyError) and e.args else e  # KeyError's str() adds quotes
        print(f"error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
