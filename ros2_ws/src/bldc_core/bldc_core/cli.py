"""`bldc`: the umbrella CLI. Each package adds its subcommands through a `register(sub, bench)` hook,
so this file knows no algorithm and imports none until its command runs."""

from __future__ import annotations

import argparse
import importlib
import sys

#: Modules that add subcommands; a package that is not installed simply adds none.
COMMAND_MODULES = ("bldc_core.evaluate", "bldc_core.results", "bldc_sim.cli", "icl.cli", "ekf.cli", "bldc_tools.cli", "uart_link.cli", "sim2real.cli")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bldc", description="bldc-icl: sensorless BLDC speed estimation tools")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    bench_p = sub.add_parser("bench", help="benchmarks that print JSON")
    bench = bench_p.add_subparsers(dest="bench_target", metavar="PART")
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name and name.startswith(exc.name):
                continue
            raise
        mod.register(sub, bench)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    fn = getattr(args, "func", None)
    if fn is None:
        parser.print_help()
        return 2
    try:
        return int(fn(args) or 0)
    except (ValueError, FileNotFoundError) as exc:
        print(f"bldc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # output piped into head & co.
        return 0


def emit_json(doc, path=None, default=None, echo: bool = True) -> None:
    """The one way commands hand out JSON: printed (unless `echo` is False and a file was asked for),
    and written atomically to `path` unless it is None or '-'."""
    import json
    import os
    from pathlib import Path

    text = json.dumps(doc, indent=2, default=default)
    to_file = path not in (None, "-", "")
    if echo or not to_file:
        print(text)
    if to_file:
        dest = Path(path)
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(dest.name + ".part")
        tmp.write_text(text + "\n")
        os.replace(tmp, dest)


def parse_assignments(items, what="parameter") -> dict:
    """['motor.rs_ohm=0.3', ...] -> {'motor.rs_ohm': 0.3}, with an error naming the bad item."""
    out = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"{what} {item!r} must look like NAME=VALUE")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = float(v)
        except ValueError:
            raise ValueError(f"{what} {k.strip()!r}: value {v!r} is not a number") from None
    return out


if __name__ == "__main__":
    sys.exit(main())
