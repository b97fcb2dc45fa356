"""The ``vla-adapter`` command. Subcommands: ``heads``, ``generate`` (scripted demos), ``bench``, ``version``.

Later subcommands (``eval``) register here the same way.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys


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

    tasks = None
    if args.tasks:
        try:
            tasks = [int(t) for t in args.tasks.split(",") if t.strip()]
        except ValueError:
            print(f"error: --tasks must be comma-separated integers, got {args.tasks!r}", file=sys.stderr)
            return 2
    try:
        gen = generate(
            args.suite, args.episodes_per_task, args.out, tasks=tasks, resolution=args.resolution, seed=args.seed,
            noise=args.noise, max_attempts=args.max_attempts, fast_render=args.fast_render,
        )  # fmt: skip
    except (ValueError, KeyError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for task, rec in gen["tasks"].items():
        print(
            f"task {task}: expert success {rec['successes']}/{rec['attempts']}, kept {rec.get('kept_episodes', 0)} "
            f"episodes / {rec.get('kept_frames', 0)} frames, {rec['time_s']:.1f} s"
        )
    print(f"wrote {args.out} ({gen['total_episodes']} episodes, {gen['total_frames']} frames)")
    return 0


def _bench(args) -> int:
    from vla_adapter.bench import main as bench_main

    return bench_main(args)


def _version(_args) -> int:
    from vla_adapter import __version__

    print(__version__)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="vla-adapter", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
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
    p.add_argument("--noise", type=float, default=0.0, help="Meta-World: std of Gaussian noise on expert actions")
    p.add_argument("--max-attempts", type=int, default=None, help="attempts per task (default 3 * episodes + 5)")
    p.add_argument("--fast-render", action="store_true", help="no MSAA/shadows/reflections: faster, pixels differ")
    p.set_defaults(func=_generate)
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
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
