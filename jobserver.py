"""Jobs without their start-up cost: a server process imports torch and the scripts once, then runs each job
(a script's command line) in a forked child of itself.

A new Python process spends ~4 CPU-s importing torch, ~2 s more on the optimiser's first use (it imports
torch._dynamo) and ~1 s on matplotlib, on the 2-core Intel Xeon: more than a smoke or test run computes.
reproduce.py runs its training, evaluation and kitting jobs here, sweep.py its training runs:
`shared().start(argv, log)` gives a handle like subprocess.Popen's (pid, poll, wait, returncode) of a job that
runs `script.main()` with sys.argv = argv[1:] (argv = [sys.executable, 'script.py', ...], a script of this
folder, imported in the child unless it is one of SCRIPTS; any other command is exec'd), its stdout and stderr in `log` (None: the caller's stderr), in a
session of its own (util.end_jobs ends it with its process group).

The server never computes (no torch thread pool, no CUDA context exists when it forks), so each child starts
as a fresh process would, with the modules already imported. It talks over its stdin (a job: one JSON line)
and stdout ('ready', 'started PID', 'ended PID STATUS'); it ends when its stdin closes.
"""
import atexit
import gc
import json
import os
import select
import signal
import subprocess
import sys
import time

SCRIPTS = ('train', 'offline_eval', 'kitting_demo')     # imported by the server: the scripts reproduce.py runs


class Job:
    """A job of the server: the subset of subprocess.Popen that reproduce.py and util.end_jobs use."""

    def __init__(self, server, pid, argv):
        self.server, self.pid, self.args, self.returncode = server, pid, argv, None

    def poll(self):
        self.server.pump()
        return self.returncode

    def wait(self, timeout=None):
        deadline = None if timeout is None else time.time() + timeout
        while self.poll() is None:
            if deadline is not None and time.time() >= deadline:
                raise subprocess.TimeoutExpired(self.args, timeout)
            self.server.pump(0.05)
        return self.returncode


class JobServer:
    """The server process, started at construction (it imports the scripts first: a few seconds); close()
    ends it. Jobs still running then keep running, as Popen's would."""

    def __init__(self):
        self.proc = subprocess.Popen([sys.executable, os.path.abspath(__file__)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, start_new_session=True)
        self.jobs, self._buf, self._started = {}, b'', None     # _started: the pid of the last 'started' (0: 'ready')
        while self._started is None:             # 'ready' is the first line
            if not self._read(None):
                raise RuntimeError(f'jobserver.py exited with status {self.proc.wait()} before it was ready; '
                                   f'run `{sys.executable} jobserver.py` to see why')

    def _read(self, timeout):
        """Read what the server wrote (waiting up to `timeout` s, None: until a line); False at its end."""
        while True:
            if b'\n' in self._buf:
                line, self._buf = self._buf.split(b'\n', 1)
                word, *rest = line.decode().split()
                if word in ('ready', 'started'):
                    self._started = int(rest[0]) if rest else 0
                elif word == 'ended' and int(rest[0]) in self.jobs:
                    self.jobs.pop(int(rest[0])).returncode = int(rest[1])
                if timeout is None:
                    return True
                continue
            if not select.select([self.proc.stdout], [], [], timeout)[0]:
                return True
            data = os.read(self.proc.stdout.fileno(), 65536)
            if not data:
                return False
            self._buf += data

    def pump(self, timeout=0):
        """Take in the server's news (jobs that ended). If the server is gone, its jobs that are no longer
        alive are counted as failed (status 1: what ended them is unknown)."""
        if not self._read(timeout):
            for pid in list(self.jobs):
                if not pid_alive(pid):
                    self.jobs.pop(pid).returncode = 1

    def start(self, argv, log=None, env=None, err=None, cwd=None):
        """Start `argv` ([python, 'script.py', *args]) with stdout and stderr in the file `log` (None: the
        stderr of the server's starter; `err`: stderr in a file of its own), in `cwd` (default: this
        process's), with the environment variables `env` set in the child; a Job."""
        path = lambda f: f and os.path.abspath(f)                                       # noqa: E731
        self.proc.stdin.write((json.dumps({'argv': list(map(str, argv)), 'log': path(log), 'err': path(err),
                                           'env': env or {}, 'cwd': os.path.abspath(cwd or os.getcwd())})
                               + '\n').encode())
        self.proc.stdin.flush()
        self._started = None
        while self._started is None:
            if not self._read(None):
                raise RuntimeError(f'jobserver.py ended while starting {argv[1]} (status {self.proc.wait()})')
        job = self.jobs[self._started] = Job(self, self._started, argv)
        return job

    def close(self):
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.proc.stdout.close()


def script_name(argv):
    """The module of a job `argv` that runs a script of this folder ([sys.executable, 'train.py', ...], the
    path relative to the current folder or absolute), or None for any other command."""
    if len(argv) < 2 or argv[0] != sys.executable or not argv[1].endswith('.py'):
        return None
    path = os.path.abspath(argv[1])
    if os.path.dirname(path) != os.path.dirname(os.path.abspath(__file__)) or not os.path.isfile(path):
        return None
    return os.path.basename(path)[:-3]


_shared = None


def shared():
    """This process's JobServer, started on first use (and again if it died); closed at exit."""
    global _shared
    if _shared is None or _shared.proc.poll() is not None:
        if _shared is None:
            atexit.register(lambda: _shared and _shared.close())
        _shared = JobServer()
    return _shared


def pid_alive(pid):
    try:
        os.kill(pid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:
        return True


# ----------------------------------------------------------------------------- the server

def run_child(line):
    """In the forked child: become the job of the JSON `line` (its session, files, environment, sys.argv)
    and run its script's main() as `python script.py` would; exit_like_python ends it."""
    job = json.loads(line)
    os.setsid()
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGCHLD):
        signal.signal(sig, signal.SIG_DFL)
    out = 2 if job['log'] is None else os.open(job['log'], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
    err = out if job['err'] is None else os.open(job['err'], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
    os.dup2(os.open(os.devnull, os.O_RDONLY), 0)
    os.dup2(out, 1)
    os.dup2(err, 2)
    os.environ.update(job['env'])
    os.chdir(job['cwd'])
    argv = job['argv']
    name = script_name(argv)
    if name is None:
        os.execvp(argv[0], argv)                # any other command runs as subprocess.Popen would run it
    sys.argv = argv[1:]
    import importlib
    import util
    exit_like_python(lambda: util.run_main(importlib.import_module(name).main))


def exit_like_python(run):
    """Call run(), then exit as the interpreter would after the script: the status of its return (0) or
    SystemExit (a message for a non-integer one), a traceback and 1 for any other exception; its non-daemon
    threads joined, its atexit functions run and stdout and stderr flushed. What it skips is the teardown of
    the modules (os._exit, as multiprocessing's forked children end): in a child of the server that costs
    ~1.8 s of the ~2 s a job that fails at once takes, and a test session runs hundreds of such jobs."""
    import threading
    try:
        run()
        code = 0
    except SystemExit as e:
        code = e.code
        if code is not None and not isinstance(code, int):
            print(code, file=sys.stderr)
            code = 1
    except BaseException:
        sys.excepthook(*sys.exc_info())
        code = 1
    threading._shutdown()           # what Py_FinalizeEx does first: join the non-daemon threads
    atexit._run_exitfuncs()
    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except (OSError, ValueError):
            pass
    os._exit((code or 0) & 0xFF)


def serve():
    """Import the scripts, then fork a child for each job line on stdin; report starts and ends on stdout."""
    import importlib
    import torch
    import torch._dynamo  # noqa: F401  (the optimiser's first use imports it: paid here once)
    import util
    for name in SCRIPTS:
        importlib.import_module(name)
    util.pyplot()                                   # matplotlib with its backend, as the scripts' figures use it
    gc.freeze()      # what is imported stays out of the children's collections (nor copied into them by one)
    if torch.cuda.is_initialized():                 # a CUDA context does not survive a fork
        raise RuntimeError('jobserver.py: CUDA was initialised while importing the scripts; its jobs could not use it')
    out = os.fdopen(os.dup(1), 'w')
    os.dup2(os.open(os.devnull, os.O_WRONLY), 1)    # nothing but the reports goes to reproduce.py's pipe

    def say(line):
        out.write(line + '\n')
        out.flush()
    say('ready')
    buf = b''
    while True:
        if select.select([0], [], [], 0.05)[0]:
            data = os.read(0, 65536)
            if not data:
                return
            buf += data
            while b'\n' in buf:
                line, buf = buf.split(b'\n', 1)
                pid = os.fork()
                if pid == 0:
                    out.close()
                    run_child(line)
                say(f'started {pid}')
        while True:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                break
            if pid == 0:
                break
            say(f'ended {pid} {os.waitstatus_to_exitcode(status)}')


if __name__ == '__main__':
    signal.signal(signal.SIGINT, signal.SIG_IGN)    # reproduce.py ends the jobs; the server ends with its stdin
    serve()
