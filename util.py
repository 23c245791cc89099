"""Shared helpers: atomic writes, JSON, figures, the folder lock, how a script and its children stop (SIGTERM,
Ctrl-C), its one-line exit on bad input, bounded argparse types, the bf16 probe and a progress bar."""
import argparse
import contextlib
import ctypes
import errno
import fcntl
import json
import math
import os
import pathlib
import signal
import subprocess
import sys
import time
import weakref


class InputError(ValueError):
    """A file, folder or flag that cannot be used; the message names it and says what to do (run_main)."""


DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


def disk_full(folder, path):
    """The InputError of a write into `folder` (of the file `path`) that found its device full."""
    return InputError(f'{folder}: no space left on its device (writing {os.path.basename(path)}). '
                      f'Free some space and rerun the same command: what is finished is kept.')


def atomic_writer(path, write_fn):
    """write_fn(tmp) on a temp file beside `path`, fsynced, then renamed onto `path`; errors name `path`."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f'.{os.path.basename(path)}.{os.urandom(6).hex()}{os.path.splitext(path)[1]}')
    try:
        open(tmp, 'x').close()          # the mode of any new file, 0o666 & ~umask (mkstemp's is 0o600)
        write_fn(tmp)
        with open(tmp, 'rb') as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(e, OSError) and e.errno in DISK_FULL:
            raise disk_full(folder, path) from None
        if isinstance(e, OSError) and e.filename == tmp:
            raise OSError(e.errno, e.strerror, path) from None
        raise


def atomic_write_bytes(path, data):
    atomic_writer(path, lambda tmp: pathlib.Path(tmp).write_bytes(data))


def write_json(path, obj):
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + '\n').encode())


def read_json(path):
    return json.loads(pathlib.Path(path).read_text())


def pyplot():
    """matplotlib.pyplot on the headless Agg backend: figures are only ever written to files."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path, dpi=110):
    """Write a matplotlib figure to `path` as a PNG, atomically, and close it."""
    atomic_writer(str(path), lambda tmp: fig.savefig(tmp, dpi=dpi, format='png'))
    pyplot().close(fig)


def image_wh(images):
    """(W, H) of an image array or tensor of shape (..., H, W, C)."""
    return int(images.shape[-2]), int(images.shape[-3])


def best_key(scores):
    """The key of the largest score in {key: score}; a tie goes to the largest key (every caller agrees)."""
    return max(scores, key=lambda k: (scores[k], k))


def memo(cache, key, fn):
    """fn(), kept in `cache` (a dict shared by the runs of one process) under `key`; no cache: just fn()."""
    if cache is not None and key not in cache:
        cache[key] = fn()
    return fn() if cache is None else cache[key]


def unique_names(paths):
    """A name per path: the folder's own, or 'parent-name' where two share it; two still alike: InputError."""
    parts = [os.path.normpath(os.path.abspath(p)).split(os.sep) for p in paths]
    names = [q[-1] for q in parts]
    names = [f'{q[-2]}-{q[-1]}' if names.count(n) > 1 else n for q, n in zip(parts, names)]
    for i, n in enumerate(names):
        if names.count(n) > 1:
            raise InputError(f'{paths[i]} and {paths[names.index(n, i + 1)]} would both be named {n!r} in '
                             f'the outputs. Pass each folder once, from folders of different names.')
    return names


LOCK_NAME = '.lock'
_held_locks = weakref.WeakSet()     # the lock files this process opened (forked children inherit them)


def hold_lock(folder, what):
    """Claim `folder` for one writer: an exclusive fcntl.flock on folder/.lock (holding 'PID WHAT') while the
    returned file is open (`with hold_lock(...):`); it dies with the process. A held folder: InputError."""
    os.makedirs(folder, exist_ok=True)
    try:
        f = open(os.path.join(folder, LOCK_NAME), 'a+')
    except OSError as e:
        why = (e.strerror or type(e).__name__).lower()
        raise InputError(f'{folder}: cannot write into this folder ({why}). Check its permissions, or pass '
                         f'another folder.') from None
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        pid, _, holder = f.read().strip().partition(' ')
        f.close()
        who = f'{holder} (pid {pid})' if holder else 'another process'      # empty: it is starting
        raise InputError(f'{folder}: in use by {who}, which is writing there. Wait for it to end, '
                         f'or pass another folder.') from None
    f.truncate(0)
    f.write(f'{os.getpid()} {what}\n')
    f.flush()
    _held_locks.add(f)
    return f


class Stopped(BaseException):
    """SIGTERM or SIGINT (args[0]) in the main thread (run_main): a BaseException, so that `except Exception`
    never swallows it while every `finally` on the way out runs."""


def as_pool_worker():
    """Call first in a pool worker's initializer: SIGTERM kills it, Ctrl-C is left to the parent,
    a forked parent's folder locks are let go, and on Linux it dies with its parent, even a SIGKILLed one."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM, signal.SIGINT})   # blocked by a parent's fork
    with open(os.devnull) as null:
        for f in list(_held_locks):
            if not f.closed:
                os.dup2(null.fileno(), f.fileno())      # the inherited lock file now points at /dev/null
    if sys.platform.startswith('linux'):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)      # 1: PR_SET_PDEATHSIG
        if os.getppid() == 1:               # the parent ended before the line above
            os.kill(os.getpid(), signal.SIGKILL)


def end_jobs(procs, grace_s=10):
    """End the process groups of the jobs `procs` (Popen, each a session leader): SIGTERM (a script stops
    through run_main, keeping what is finished), then SIGKILL to what is left of each after grace_s."""
    def signal_group(proc, sig):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, sig)
    for proc in procs:
        signal_group(proc, signal.SIGTERM)
    deadline = time.time() + grace_s
    for proc in procs:
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(max(0.0, deadline - time.time()))
        signal_group(proc, signal.SIGKILL)     # the job, or children of it that outlived it
        proc.wait()


def fail(msg):
    """End the script: `msg` as one line on stderr, exit status 1, no traceback."""
    raise SystemExit(' '.join(str(msg).split()))


def run_main(main):
    """Run a script's main(): bad input (an InputError, an OSError on a named path) ends it with one line and
    exit status 1; SIGTERM or Ctrl-C, once every `finally` has run, with one line and 128 + the signal."""
    def stop(signum, frame):
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, signal.SIG_IGN)          # a second signal while stopping is ignored
        raise Stopped(signum)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, stop)
    prog = os.path.basename(sys.argv[0])
    try:
        main()
    except Stopped as e:
        print(f'{prog}: stopped by {signal.Signals(e.args[0]).name}; rerun the same command to resume.',
              file=sys.stderr, flush=True)
        raise SystemExit(128 + e.args[0]) from None
    except InputError as e:
        fail(f'{prog}: {e}')
    except OSError as e:
        if e.filename is None and e.errno in DISK_FULL:
            fail(f'{prog}: no space left on a device. Free some space and rerun the same command: what is '
                 f'finished is kept.')
        if e.filename is None:
            raise
        why = 'a file is in the way of a folder' if isinstance(e, (FileExistsError, NotADirectoryError)) \
            else (e.strerror or type(e).__name__).lower()
        fail(f'{prog}: {e.filename}: {why}. Check the path, or pass another one.')


class ArgParser(argparse.ArgumentParser):
    """argparse with run_main's one-line error (`prog: argument --flag: what is wrong`), exit status 1."""

    def error(self, message):
        fail(f'{self.prog}: {message}')


def _bounded(kind, lo=None, hi=None, lo_open=False):
    """An argparse type: `kind` (int or float) within [lo, hi] (lo excluded when lo_open); floats finite."""
    bounds = ([f'> {lo}' if lo_open else f'>= {lo}'] if lo is not None else []) \
        + ([f'<= {hi}'] if hi is not None else [])
    what = f'{"an integer" if kind is int else "a finite number"} {" and ".join(bounds)}'.rstrip()

    def parse(text):
        try:
            v = kind(text)
            ok = (kind is int or math.isfinite(v)) and (lo is None or (v > lo if lo_open else v >= lo)) \
                and (hi is None or v <= hi)
        except ValueError:
            ok = False
        if not ok:
            raise argparse.ArgumentTypeError(f'must be {what}, got {text!r}')
        return v
    parse.__name__ = f'{kind.__name__}_in_range'
    return parse


def int_in(lo=None, hi=None):
    return _bounded(int, lo, hi)


def float_in(lo=None, hi=None, lo_open=False):
    return _bounded(float, lo, hi, lo_open)


positive_int = int_in(1)
nonneg_int = int_in(0)
thread_count = int_in(0, os.cpu_count() or 1)     # torch threads: 0 (its default) up to the cores


def fast_bf16():
    """True on CUDA and on CPUs with AMX or AVX512-BF16 (oneDNN falls back to slow kernels elsewhere)."""
    import torch                    # here, not at the top: util stays importable without torch
    cpuinfo = pathlib.Path('/proc/cpuinfo')     # Linux; elsewhere only CUDA counts
    flags = cpuinfo.read_text().split() if cpuinfo.exists() else []
    return torch.cuda.is_available() or 'amx_tile' in flags or 'avx512_bf16' in flags


def use_bf16(precision):
    """Run the encoders under bf16 autocast for this precision setting? 'bf16', 'fp32', or 'auto':
    bf16 where the hardware has bf16 matrix units (fast_bf16); the losses and scores stay fp32.
    Note: an AVX2-only CPU (no AMX) runs bf16 convolutions ~7x slower than fp32, so 'auto' is fp32 there."""
    if precision not in ('auto', 'bf16', 'fp32'):
        raise ValueError(f"precision must be 'auto', 'bf16' or 'fp32', not {precision!r}")
    return precision == 'bf16' or (precision == 'auto' and fast_bf16())


def _hms(s):
    m, s = divmod(int(max(s, 0)), 60)
    return f'{m // 60}:{m % 60:02d}:{s:02d}'


class Progress(contextlib.AbstractContextManager):
    """A one-line progress bar on stderr, apart from a script's stdout: count, rate, elapsed, ETA and the
    info of the last update(n, **info) (loss=0.31). On a non-terminal it writes a line every ~10 s."""

    def __init__(self, total, desc='', unit='it', start=0, stream=None):
        self.total, self.desc, self.unit, self.n, self.start, self.info = total, desc, unit, start, start, ''
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.t0 = self.t_last = time.time()
        self._draw(force=True)

    def update(self, n=1, **info):
        self.n += n
        if info:
            self.info = ' '.join(f'{k}={v:.4g}' if isinstance(v, float) else f'{k}={v}'
                                 for k, v in info.items())
        self._draw()

    def _draw(self, force=False, end=''):
        now = time.time()
        if not force and now - self.t_last < (0.2 if self.tty else 10.0):
            return
        self.t_last, el = now, now - self.t0
        rate = (self.n - self.start) / el if el > 0 else 0.0
        full = int(20 * self.n / self.total) if self.total else 20
        eta = _hms((self.total - self.n) / rate) if rate > 0 else '--:--:--'
        line = (f'{self.desc} [{"#" * full:.<20}] {self.n}/{self.total} {rate:.1f} {self.unit}/s elapsed '
                f'{_hms(el)} eta {eta} {self.info}')
        self.stream.write(f'\r\x1b[2K{line.rstrip()}{end}' if self.tty else line.rstrip() + '\n')
        self.stream.flush()

    def close(self):
        self._draw(force=True, end='\n' if self.tty else '')

    def __exit__(self, *exc):
        self.close()
