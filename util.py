"""Small shared helpers: atomic file writes, JSON, figures, image sizes, a progress bar,
a folder lock, and the one-line exit of a script on bad input.

Kept dependency-free (no tqdm): the bar writes to stderr so that it never
mixes with a script's stdout summary or PyBullet's own prints.
"""
import argparse
import fcntl
import json
import math
import os
import secrets
import sys
import time


def _new_temp_file(folder, prefix, suffix):
    """Create an empty, unused file in `folder` with the mode any newly created file
    gets (0o666 & ~umask); tempfile.mkstemp would make it owner-only (0o600)."""
    while True:
        tmp = os.path.join(folder, f'{prefix}{secrets.token_hex(6)}{suffix}')
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            return tmp
        except FileExistsError:
            continue


def atomic_writer(path, write_fn):
    """Call write_fn(tmp_path) and rename the result onto `path` atomically
    (a temp file in the same folder, fsynced, then os.replace). The file gets
    the mode the user's umask gives a newly created file."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = _new_temp_file(folder, '.' + os.path.basename(path) + '.', os.path.splitext(path)[1] or '.tmp')
    try:
        write_fn(tmp)
        with open(tmp, 'rb') as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path, data):
    """Write `data` to `path` atomically."""
    def write(tmp):
        with open(tmp, 'wb') as f:
            f.write(data)
    atomic_writer(path, write)


def write_json(path, obj):
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + '\n').encode())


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
    """The key of the largest score in {key: score}; a tie goes to the largest key, so every caller
    that chooses among the same scores (e.g. the colour match's patch on Val Train) picks the same."""
    return max(scores, key=lambda k: (scores[k], k))


def read_json(path):
    with open(path) as f:
        return json.load(f)


class InputError(ValueError):
    """A file, folder or flag given to a script that cannot be used. The message
    names it and says what to do; run_main prints it as one line."""


LOCK_NAME = '.lock'


def hold_lock(folder, what):
    """Claim `folder` for one writer: an exclusive fcntl.flock on folder/.lock, which then holds
    'PID WHAT'. Returns the open lock file; the lock lasts while it is open (`with hold_lock(...):`),
    and dies with the process, so a killed writer leaves no stale lock. A folder that another
    process holds is refused with an InputError naming that process."""
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, LOCK_NAME)
    try:
        f = open(path, 'a+')
    except OSError as e:
        raise InputError(f'{folder}: cannot write into this folder ({(e.strerror or type(e).__name__).lower()}). '
                         f'Check its permissions, or pass another folder.') from None
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().split()
        f.close()
        who = f'{" ".join(holder[1:])} (pid {holder[0]})' if len(holder) >= 2 else 'another process'
        raise InputError(f'{folder}: in use by {who}, which is writing there. Wait for it to end, '
                         f'or pass another folder.') from None
    f.truncate(0)
    f.write(f'{os.getpid()} {what}\n')
    f.flush()
    return f


def fail(msg):
    """End the script: `msg` as one line on stderr, exit status 1, no traceback."""
    raise SystemExit(' '.join(str(msg).split()))


def run_main(main):
    """Run a script's main(). Bad input (an InputError, or an OSError on a named
    path: a missing folder, a file where a folder should be) ends it with one
    line naming the input, prefixed with the script's name, and exit status 1."""
    prog = os.path.basename(sys.argv[0])
    try:
        main()
    except InputError as e:
        fail(f'{prog}: {e}')
    except OSError as e:
        if e.filename is None:
            raise
        why = 'a file is in the way of a folder' if isinstance(e, (FileExistsError, NotADirectoryError)) \
            else (e.strerror or type(e).__name__).lower()
        fail(f'{prog}: {e.filename}: {why}. Check the path, or pass another one.')


class ArgParser(argparse.ArgumentParser):
    """argparse with run_main's one-line error: `prog: argument --flag: what is wrong and the allowed
    range`, exit status 1, no usage block and no traceback."""

    def error(self, message):
        fail(f'{self.prog}: {message}')


def _bounded(kind, lo=None, hi=None, lo_open=False):
    """An argparse type: `kind` (int or float) within [lo, hi] (lo excluded when lo_open); floats must be finite."""
    what = 'an integer' if kind is int else 'a finite number'
    rng = ' and '.join(x for x in ((f'> {lo}' if lo_open else f'>= {lo}') if lo is not None else '',
                                   f'<= {hi}' if hi is not None else '') if x)

    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f'must be {what}{" " + rng if rng else ""}, got {text!r}') from None
        bad = (kind is float and not math.isfinite(v)) or (lo is not None and (v <= lo if lo_open else v < lo)) \
            or (hi is not None and v > hi)
        if bad:
            raise argparse.ArgumentTypeError(f'must be {what}{" " + rng if rng else ""}, got {text!r}')
        return v
    parse.__name__ = f'{kind.__name__}_in_range'
    return parse


def int_in(lo=None, hi=None):
    """argparse type: an int in [lo, hi] (None: unbounded on that side)."""
    return _bounded(int, lo, hi)


def float_in(lo=None, hi=None, lo_open=False):
    """argparse type: a finite float in [lo, hi], or (lo, hi] with lo_open."""
    return _bounded(float, lo, hi, lo_open)


positive_int = int_in(1)            # argparse types of the common kinds
nonneg_int = int_in(0)
positive_float = float_in(0, lo_open=True)


def _fmt_time(s):
    s = int(max(s, 0))
    return f'{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}' if s >= 3600 else f'{s // 60:02d}:{s % 60:02d}'


class Progress:
    """A one-line progress bar on stderr: count, rate, elapsed and ETA.

    `unit` names what is counted; `update(n, **info)` adds n and shows info
    (e.g. loss=0.31). On a non-terminal stderr it prints a line every ~10 s.
    """

    def __init__(self, total, desc='', unit='it', start=0, stream=None):
        self.total, self.desc, self.unit = total, desc, unit
        self.n = self.start = start
        self.t0 = self.t_last = time.time()
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.info = ''
        self._draw(force=True)

    def update(self, n=1, **info):
        self.n += n
        if info:
            self.info = ' '.join(f'{k}={v:.4g}' if isinstance(v, float) else f'{k}={v}' for k, v in info.items())
        self._draw()

    def _draw(self, force=False, end=''):
        now = time.time()
        if not force and now - self.t_last < (0.2 if self.tty else 10.0):
            return
        self.t_last = now
        el = now - self.t0
        rate = (self.n - self.start) / el if el > 0 else 0.0
        eta = (self.total - self.n) / rate if rate > 0 else float('nan')
        frac = self.n / self.total if self.total else 1.0
        bar = '#' * int(20 * frac) + '.' * (20 - int(20 * frac))
        eta_s = _fmt_time(eta) if eta == eta else '--:--'
        line = (f'{self.desc} [{bar}] {self.n}/{self.total} {rate:.1f} {self.unit}/s '
                f'elapsed {_fmt_time(el)} eta {eta_s} {self.info}').rstrip()
        self.stream.write(('\r\x1b[2K' + line + end) if self.tty else (line + '\n'))
        self.stream.flush()

    def close(self):
        self._draw(force=True, end='\n' if self.tty else '')

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
