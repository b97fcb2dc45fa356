"""The ``vla-adapter`` command. Subcommands: ``heads`` (what can be built), ``version``.

Later subcommands (``generate``, ``eval``, ``bench``) register here the same way.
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
    sub.add_parser("version", help="print the package version").set_defaults(func=_version)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
