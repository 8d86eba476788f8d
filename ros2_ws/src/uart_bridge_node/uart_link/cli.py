"""`bldc board-emulator`, `bldc uart-bridge` and `bldc bench uart` (imports no rclpy at import time)."""

from __future__ import annotations

import argparse


def add_emulator_args(p: argparse.ArgumentParser):
    p.add_argument("--pty", action="store_true", required=True,
                   help="serve a pseudo-terminal (the only transport; a real board needs no emulator)")
    p.add_argument("--link", default="/tmp/bldc-board", help="symlink to the pty the bridge opens (port:=...)")
    p.add_argument("--duration", type=float, default=0.0, help="seconds to run; 0 = until Ctrl-C")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulator and of the fault injection")
    p.add_argument("--corrupt-rate", type=float, default=0.0, help="fraction of packets with 1-3 flipped bits")
    p.add_argument("--drop-rate", type=float, default=0.0, help="fraction of packets dropped")
    p.add_argument("--garbage-rate", type=float, default=0.0, help="fraction of packets preceded by 1-64 random bytes")
    p.add_argument("--stall", action="append", metavar="T:DUR", help="TX silent for DUR s at T s after the datalog starts")
    p.add_argument("--disconnect", action="append", metavar="T:DUR", help="the pty vanishes for DUR s at T s")
    p.add_argument("--fault", action="append", metavar="T:DUR", help="over-current board fault at T s, active DUR s")
    p.add_argument("--fault-delay", type=float, default=1.0, help="rate-based faults start this long after the datalog")
    p.add_argument("--clock-ppm", type=float, default=0.0, help="board crystal error (the bridge estimates it)")
    p.add_argument("--tick0", type=int, default=0, help="initial board counter (e.g. 4294900000 to test the wrap)")
    p.add_argument("--no-payload-crc", action="store_true", help="behave like stock MCSDK 6 (DATA_CRC = 0)")
    p.add_argument("--comm-watchdog", type=float, default=1.0,
                   help="board-side stop after this long without a host packet (0 = off, as stock firmware)")
    p.add_argument("--record", help="write the samples sent (npz) and events (json beside it) here")


def register(sub, bench):
    emu = sub.add_parser("board-emulator", help="EVSPIN32G4 board emulator (MCP over ASPEP) on a pty, "
                                                "driven by the simulator, with fault injection")
    add_emulator_args(emu)
    emu.set_defaults(func=cmd_emulator)

    br = sub.add_parser("uart-bridge", help="run the UART bridge node (same as `ros2 run uart_bridge_node "
                                            "uart_bridge_node`)")
    br.add_argument("--port", help="serial device, e.g. /dev/ttyACM0 or the emulator's --link")
    br.add_argument("--baud", type=int)
    br.add_argument("--autostart", action="store_true", help="start the motor after the handshake")
    br.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, metavar="ARG")
    br.set_defaults(func=cmd_bridge)

    b = bench.add_parser("uart", help="bridge vs board emulator: delivery, order, corruption, recovery, safety")
    b.add_argument("--duration", type=float, default=60.0, help="seconds of the clean 1 kHz scenario")
    b.add_argument("--fault-duration", type=float, default=20.0, help="seconds of each fault scenario")
    b.add_argument("--scenarios", default="all", help="comma list of: " + ", ".join(SCENARIO_NAMES) + " (or all)")
    b.add_argument("--fuzz-mb", type=float, default=10.0, help="MB of random bytes into the parser (0 = skip)")
    b.add_argument("--estimator", default="ekf", choices=("ekf", "none"), help="estimator node downstream in 'clean'")
    b.add_argument("--keep", help="keep the raw records of every scenario in this folder")
    b.add_argument("--json", nargs="?", const="-", default="-", help="write JSON here (default stdout)")
    b.set_defaults(func=cmd_bench)


SCENARIO_NAMES = ("clean", "corrupt_1pct_disconnect_2s", "garbage", "dropped_1pct", "stall", "board_fault", "fuzz")


def cmd_emulator(args):
    from .emulator import main_emulator

    return main_emulator(args)


def cmd_bridge(args):
    from uart_bridge_node.node import main

    p = []
    if args.port:
        p += ["-p", f"port:={args.port}"]
    if args.baud:
        p += ["-p", f"baud:={args.baud}"]
    if args.autostart:
        p += ["-p", "autostart:=true"]
    extra = list(args.ros_args or [])
    return main(["uart_bridge_node", *(["--ros-args", *p, *extra] if p or extra else [])])


def cmd_bench(args):
    from .bench import run_bench

    return run_bench(args)
