"""Benchmarks: measure and print; never part of the tests.

    python bench.py collect    ms/sample, share of time in getCameraImage, 2-worker speed-up
    python bench.py train      training samples/s, fp32 vs bf16, time outside the encoders
    python bench.py kitting    Eq. 1 / Eq. 2 / pose step timings

Each subcommand takes its own flags (`python bench.py collect --help`).
"""
import importlib
import sys

from util import run_main

COMMANDS = {'collect': 'collect', 'train': 'train', 'kitting': 'kitting_demo'}

if __name__ == '__main__':
    if len(sys.argv) < 2 or sys.argv[1] not in COMMANDS:
        sys.exit(__doc__)
    run_main(lambda: importlib.import_module(COMMANDS[sys.argv[1]]).benchmark(sys.argv[2:]))
