"""Small shared helpers: atomic file writes, JSON, figures, image sizes, a memo, a progress bar,
a folder lock, the one-line exit of a script on bad input, bounded flags, a script's flags from its config
dataclass (arg, config_parser), the bf16 hardware probe (fast_bf16, use_bf16), and the one way a script
and its children stop on SIGTERM or Ctrl-C.

Kept dependency-free (no tqdm): the bar writes to stderr so that it never
mixes with a script's stdout summary or PyBullet's own prints.
"""
import argparse
import ctypes
import dataclasses
import errno
import fcntl
import json
import math
import os
import secrets
import signal
import subprocess
import sys
import time
import weakref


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
    try:
        tmp = _new_temp_file(folder, '.' + os.path.basename(path) + '.', os.path.splitext(path)[1] or '.tmp')
    except OSError as e:
        if e.errno in DISK_FULL:
            raise disk_full(folder, path) from None
        raise OSError(e.errno, e.strerror, path) from None     # the user's path, not the temp file's name
    try:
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


def memo(cache, key, fn):
    """fn(), kept in `cache` (a dict shared by the runs of one process) under `key`; no cache: just fn()."""
    if cache is None:
        return fn()
    if key not in cache:
        cache[key] = fn()
    return cache[key]


class InputError(ValueError):
    """A file, folder or flag given to a script that cannot be used. The message
    names it and says what to do; run_main prints it as one line."""


DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


def disk_full(folder, path):
    """The InputError of a write into `folder` (of the file `path`) that found its device full."""
    return InputError(f'{folder}: no space left on its device (writing {os.path.basename(path)}). '
                      f'Free some space and rerun the same command: what is finished is kept.')


LOCK_NAME = '.lock'
_held_locks = weakref.WeakSet()     # the lock files this process opened (forked children inherit them)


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
        raise InputError(f'{folder}: cannot write into this folder '
                         f'({(e.strerror or type(e).__name__).lower()}). '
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
    _held_locks.add(f)
    return f


def drop_inherited_locks():
    """In a forked child: let go of the parent's folder locks (the child's copies of their files point at
    /dev/null), so that the locks end with the parent even while the child lives on."""
    devnull = os.open(os.devnull, os.O_RDONLY)
    for f in list(_held_locks):
        if not f.closed:
            os.dup2(devnull, f.fileno())
    os.close(devnull)


# ----------------------------------------------------------------------------- stopping: SIGTERM, Ctrl-C

class Stopped(BaseException):
    """Raised in the main thread by SIGTERM or SIGINT (stop_on_signals). A BaseException, as
    KeyboardInterrupt is: `except Exception` never swallows it, while every `finally` and `with` on
    the way out still runs (locks released, pools and jobs ended, temp files removed)."""

    def __init__(self, signum):
        super().__init__(signum)
        self.signum = signum


def stop_on_signals():
    """Make SIGTERM and SIGINT raise Stopped in the main thread; a second signal while stopping is ignored."""
    def handler(signum, frame):
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, signal.SIG_IGN)
        raise Stopped(signum)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, handler)


def as_pool_worker():
    """Set up a worker process of a pool (call first in its initializer): SIGTERM kills it (the parent
    ends its pool with SIGTERM), Ctrl-C is left to the parent, the parent's folder locks are dropped, and
    on Linux it dies with its parent, even one killed with SIGKILL."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM, signal.SIGINT})   # blocked by a parent's fork
    drop_inherited_locks()
    if sys.platform.startswith('linux'):
        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        if os.getppid() == 1:               # the parent ended before the line above
            os._exit(1)


def end_pool(procs):
    """SIGTERM the live processes of a pool, {pid: multiprocessing.Process} (ProcessPoolExecutor's)."""
    for proc in list(procs.values()):
        if proc.is_alive():
            proc.terminate()


def end_jobs(procs, grace_s=10):
    """End the process groups of the jobs `procs` (Popen, each a session leader): SIGTERM to
    each group (a script stops through run_main, keeping what is finished), then SIGKILL to what is left of
    them after grace_s."""
    def signal_group(proc, sig):
        try:
            os.killpg(proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass
    for proc in procs:
        signal_group(proc, signal.SIGTERM)
    deadline = time.time() + grace_s
    for proc in procs:
        try:
            proc.wait(max(0.0, deadline - time.time()))
        except subprocess.TimeoutExpired:
            pass
        signal_group(proc, signal.SIGKILL)     # the job, or children of it that outlived it
        proc.wait()


def fail(msg):
    """End the script: `msg` as one line on stderr, exit status 1, no traceback."""
    raise SystemExit(' '.join(str(msg).split()))


def run_main(main):
    """Run a script's main(). Bad input (an InputError, or an OSError on a named
    path: a missing folder, a file where a folder should be) ends it with one
    line naming the input, prefixed with the script's name, and exit status 1.
    SIGTERM or Ctrl-C ends it with its children and one line, exit status 128 + the
    signal's number (143, 130), once every `finally` on the way out has run."""
    prog = os.path.basename(sys.argv[0])
    stop_on_signals()
    try:
        main()
    except Stopped as e:
        print(f'{prog}: stopped by {signal.Signals(e.signum).name}; rerun the same command to resume.',
              file=sys.stderr, flush=True)
        raise SystemExit(128 + e.signum) from None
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
    """argparse with run_main's one-line error: `prog: argument --flag: what is wrong and the allowed
    range`, exit status 1, no usage block and no traceback."""

    def error(self, message):
        fail(f'{self.prog}: {message}')


def _bounded(kind, lo=None, hi=None, lo_open=False):
    """An argparse type: `kind` (int or float) within [lo, hi] (lo excluded when lo_open); floats must be
    finite."""
    what = 'an integer' if kind is int else 'a finite number'
    rng = ' and '.join(x for x in ((f'> {lo}' if lo_open else f'>= {lo}') if lo is not None else '',
                                   f'<= {hi}' if hi is not None else '') if x)

    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f'must be {what}{" " + rng if rng else ""}, '
                                             f'got {text!r}') from None
        bad = (kind is float and not math.isfinite(v)) \
            or (lo is not None and (v <= lo if lo_open else v < lo)) \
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
# torch CPU threads: 0 (torch's default) up to the host's cores; more only oversubscribe them, and
# ~10^5 threads crash OpenMP
thread_count = int_in(0, os.cpu_count() or 1)


# ---------------------------------------------------------------------------- a config dataclass -> its flags

def arg(default=None, help='', *, bound=None, factory=None, required=False, choices=None, nargs=None,
        metavar=None, aliases=(), shown=None):
    """A field of a script's config dataclass with what its flag needs (config_parser): `help`, its --help
    text; `bound`, an argparse type of this module (positive_int, int_in(lo, hi), ...) checked as the flag is
    parsed; `factory`, a default_factory (a list); `required`, `choices`, `nargs`, `metavar` as in argparse;
    `aliases`, more flag names that work the same (old names); `shown`, the default as --help writes it
    (else str(default)). help, shown and choices may be functions of no argument, called as the parser is
    built (a text from presets.PRESETS, which tests change; choices from a module imported late)."""
    meta = dict(help=help, bound=bound, required=required, choices=choices, nargs=nargs, metavar=metavar,
                aliases=tuple(aliases), shown=shown)
    if factory:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _now(x):
    return x() if callable(x) else x


def _default_text(f, default, presets):
    """The '(required)' or '(default: ...)' that ends a flag's --help."""
    m = f.metadata
    if m['required']:
        return ' (required)'
    if presets and f.name in next(iter(presets.values())):
        return ' (default: from --preset; ' + ', '.join(f'{p}: {v[f.name]}' for p, v in presets.items()) + ')'
    if m['shown'] is not None:
        return f' (default: {_now(m["shown"])})'
    if f.type is bool:
        return ' (default: on)' if default else ' (default: off)'
    if default == []:
        return ' (default: none)'
    return '' if default is None else f' (default: {default})'


def add_config_args(parser, config, presets=None):
    """Add a flag per field of the dataclass `config` (fields made with arg) to `parser`: --batch-size for
    batch_size, plus its aliases. The fields of config's own body come first, then those it inherits (a
    shared block, e.g. textures.TextureConfig). A bool is --x (store_true), or --x/--no-x when its default
    is on. presets: {preset: {field: value}}; a field named there defaults to None (its script fills it in
    from --preset) and its --help lists each preset's value."""
    own = config.__dict__.get('__annotations__', {})
    for f in sorted(dataclasses.fields(config), key=lambda f: f.name not in own):
        m = f.metadata
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        kw = dict(help=_now(m['help']) + _default_text(f, default, presets))
        if f.type is bool:
            kw.update(action=argparse.BooleanOptionalAction if default else 'store_true', default=default)
        else:
            example = next(iter(presets.values())).get(f.name) if presets else None
            typ = m['bound'] or type(example if example is not None else default)
            kw.update(default=None if example is not None else default, required=m['required'],
                      choices=_now(m['choices']))
            if typ not in (str, type(None), list, tuple):
                kw['type'] = typ
            kw.update({k: m[k] for k in ('nargs', 'metavar') if m[k] is not None})
        parser.add_argument('--' + f.name.replace('_', '-'), *m['aliases'], **kw)
    return parser


def config_parser(config, presets=None, **kwargs):
    """An ArgParser(**kwargs) with the flags of the config dataclass `config` (add_config_args)."""
    return add_config_args(ArgParser(**kwargs), config, presets)


def fast_bf16():
    """True on CUDA and on CPUs with AMX or AVX512-BF16 (oneDNN falls back to slow kernels elsewhere)."""
    import torch                    # here, not at the top: util stays importable without torch
    if torch.cuda.is_available():
        return True
    cpu = torch.cpu
    return any(getattr(cpu, f, lambda: False)()
               for f in ('_is_amx_tile_supported', '_is_avx512_bf16_supported'))


def use_bf16(precision):
    """Run the encoders under bf16 autocast for this precision setting? 'bf16', 'fp32', or 'auto':
    bf16 where the hardware has bf16 matrix units (fast_bf16); the losses and scores stay fp32.
    Note: an AVX2-only CPU (no AMX) runs bf16 convolutions ~7x slower than fp32, so 'auto' is fp32 there."""
    if precision not in ('auto', 'bf16', 'fp32'):
        raise ValueError(f"precision must be 'auto', 'bf16' or 'fp32', not {precision!r}")
    return precision == 'bf16' or (precision == 'auto' and fast_bf16())


def unique_names(paths):
    """A name per path for keys and file names: the folder's own name, or 'parent-name' where two share
    it; InputError when two paths still share one (the same folder twice)."""
    parts = [os.path.normpath(os.path.abspath(p)).split(os.sep) for p in paths]
    names = [q[-1] for q in parts]
    names = [f'{q[-2]}-{q[-1]}' if names.count(n) > 1 else n for q, n in zip(parts, names)]
    for i, n in enumerate(names):
        if names.count(n) > 1:
            j = names.index(n, i + 1)
            raise InputError(f'{paths[i]} and {paths[j]} would both be named {n!r} in the outputs. Pass each '
                             f'folder once, from folders of different names.')
    return names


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
            self.info = ' '.join(f'{k}={v:.4g}' if isinstance(v, float) else f'{k}={v}'
                                 for k, v in info.items())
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
