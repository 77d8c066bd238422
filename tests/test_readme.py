"""Every fenced code block of README.md runs as copied.

The blocks are found by parsing README.md, so the test follows the README as it changes. A
block's fence says what it is: ```` ```python ````, ```` ```bash ```` (``sh``, ``shell``,
``console``) or ```` ```text ```` (not code: diagrams, output). A fence without a language is
an error (say ``text`` if it is not code). Words after the language are tags:

- ``illustrative`` (or a first line ``# illustrative``): not checked, for a fragment that is not
  meant to run; keep them few;
- ``federation`` (bash): the block's commands are one federation, one terminal each. The fast
  suite checks each command; the slow test runs them all at once, for real.

Checks:

- A python block whose first line is ``# <path>.py`` is a file that the README's commands use:
  it is compiled, and written at ``<path>`` wherever the other blocks run. If a command names it
  (``kcfed-client --app pkg.mod:factory``, ``kcfed-server --strategy pkg.mod:Class``), the client
  or strategy is built as the CLI builds it and runs two FedAvg rounds over kcfed's in-process
  transport (:class:`kcfed.server.MemoryTransport`), with no failure. Any other python block is
  a script, run as copied in a temporary folder (with the file blocks written there).
- A bash block is checked command by command (continued lines joined, comments, ``&``, ``;``
  and ``&&`` understood): a ``kcfed-*`` command must be a console script of ``pyproject.toml``
  and its arguments must parse with the real CLI (every option name, every value's type, the
  subcommands), with the command bodies replaced by a recorder so nothing starts; ``make``
  targets must exist (``make -n``); ``python -m pytest`` paths must exist, and ``python x.py``
  must name a file block or a file of the repo; any other program must be a file of the repo
  or on ``PATH``.
- ``federation`` blocks run for real (slow): every ``tcp/<host>:<port>`` of the block and of the
  file blocks gets a free port, every ``--data`` folder and ``./factory*`` argument is made
  with :func:`kcfed.data.write_synthetic_factory`, every process must exit 0 and every round
  recorded in a ``metrics.jsonl`` must have each client's fit and no failure.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import io
import json
import re
import shlex
import shutil
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import typer
import typer.main

from kcfed.data import write_synthetic_factory
from kcfed.launch import Federation, free_port

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench.common import judge_rounds, kcfed_round  # noqa: E402

PYTHON = {"python", "py", "python3"}
SHELL = {"bash", "sh", "shell", "console"}
TEXT = {"text"}
OPERATORS = {"&", "&&", ";", "||", "|"}
BUILTINS = {"cd", "export", "mkdir", "cp", "ls", "cat", "echo", "source", "rm", "mv"}
ENDPOINT = re.compile(r"tcp/(127\.0\.0\.1|localhost|0\.0\.0\.0):(\d+)")
FACTORY = re.compile(r"^(\./)?factory[\w-]*$")


@dataclass
class Block:
    """One fenced block of a markdown file."""

    lang: str
    tags: set[str]
    line: int  # the fence's line, 1-based
    code: str
    path: str | None = None  # python file blocks: the ``# <path>.py`` of the first line

    @property
    def name(self) -> str:
        return f"README.md:{self.line} ({self.lang}{' ' + self.path if self.path else ''})"

    @property
    def illustrative(self) -> bool:
        first = self.code.lstrip().splitlines()[0] if self.code.strip() else ""
        return "illustrative" in self.tags or first.strip().lower() == "# illustrative"


@dataclass
class Command:
    """One simple command of a shell block."""

    argv: list[str]
    background: bool = False
    env: dict[str, str] = field(default_factory=dict)


def parse_blocks(text: str) -> list[Block]:
    """The fenced blocks of a markdown text (```` ``` ```` or ``~~~`` fences)."""
    out: list[Block] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        m = re.match(r"^(\s*)(`{3,}|~{3,})(.*)$", lines[i])
        if not m:
            i += 1
            continue
        indent, fence, info = m.group(1), m.group(2), m.group(3).strip()
        start, body = i + 1, []
        i += 1
        while i < len(lines) and not re.match(rf"^\s*{re.escape(fence[0])}{{{len(fence)},}}\s*$",
                                              lines[i]):
            body.append(lines[i][len(indent):] if lines[i].startswith(indent) else lines[i])
            i += 1
        if i >= len(lines):
            raise AssertionError(f"README.md:{start}: a fence that is never closed")
        i += 1
        words = info.split()
        block = Block(words[0].lower() if words else "", set(words[1:]), start, "\n".join(body))
        header = re.match(r"^#\s*([\w./-]+\.py)\b", body[0].strip()) if body else None
        if block.lang in PYTHON and header:
            block.path = header.group(1)
        out.append(block)
    return out


def parse_commands(code: str) -> list[Command]:
    """The simple commands of a shell block (no expansion; ``NAME=value`` prefixes kept)."""
    logical: list[str] = []
    cont = ""
    for raw in code.splitlines():
        if raw.rstrip().endswith("\\"):
            cont += raw.rstrip()[:-1] + " "
            continue
        logical.append(cont + raw)
        cont = ""
    if cont:
        logical.append(cont)
    out: list[Command] = []
    for line in logical:
        lex = shlex.shlex(line, posix=True, punctuation_chars=True)
        lex.whitespace_split = True
        cur: list[str] = []
        for tok in [*lex, ";"]:
            if tok in OPERATORS:
                if cur:
                    env = {}
                    while cur and re.match(r"^[A-Za-z_]\w*=", cur[0]):
                        k, _, v = cur.pop(0).partition("=")
                        env[k] = v
                    if cur:
                        out.append(Command(cur, background=tok == "&", env=env))
                cur = []
            else:
                cur.append(tok)
    return out


def readme_blocks() -> list[Block]:
    return parse_blocks(README.read_text())


def file_blocks(blocks: list[Block]) -> dict[str, Block]:
    return {b.path: b for b in blocks if b.path and not b.illustrative}


def shell_blocks(blocks: list[Block]) -> list[Block]:
    return [b for b in blocks if b.lang in SHELL and not b.illustrative]


def scripts() -> dict[str, str]:
    """``kcfed-*`` console scripts: name -> ``module:function``."""
    return tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]


def write_files(blocks: dict[str, Block], where: Path, ports: dict[str, str] | None = None) -> None:
    for path, b in blocks.items():
        dest = where / path
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_text(_with_ports(b.code, ports or {}) + "\n")


def _with_ports(text: str, ports: dict[str, str]) -> str:
    return ENDPOINT.sub(lambda m: f"tcp/{m.group(1)}:{ports.get(m.group(2), m.group(2))}", text)


# -- the CLI, parsed but not run ------------------------------------------------------------------
def cli_parse(prog: str, args: list[str]) -> list[tuple[tuple[str, ...], dict[str, Any]]]:
    """Parse ``prog args`` with the real CLI; returns the commands it would run, with their
    parameters. Every command body is replaced by a recorder, so nothing starts."""
    spec = scripts()[prog]
    module = importlib.import_module(spec.partition(":")[0])
    apps = [v for v in vars(module).values() if isinstance(v, typer.Typer)]
    app = getattr(module, "app", apps[0] if apps else None)
    assert isinstance(app, typer.Typer), f"{prog}: no typer app in {module.__name__}"
    root = typer.main.get_command(app)
    calls: list[tuple[tuple[str, ...], dict[str, Any]]] = []

    def patch(cmd: Any, path: tuple[str, ...]) -> None:
        if cmd.callback is not None:
            cmd.callback = lambda *a, _p=path, **kw: calls.append((_p, kw))
        for name, sub in (getattr(cmd, "commands", None) or {}).items():
            patch(sub, (*path, name))

    patch(root, ())
    try:
        root.main(args=list(args), prog_name=prog, standalone_mode=False)
    except typer.Exit as exc:  # --help and the like
        assert exc.exit_code == 0, f"{prog} {shlex.join(args)}: exit {exc.exit_code}"
    except Exception as exc:
        fmt = getattr(exc, "format_message", None)
        why = " ".join((fmt() if callable(fmt) else str(exc)).split())
        raise AssertionError(f"{prog} {shlex.join(args)}: {why}") from None
    return calls


def check_command(cmd: Command, files: dict[str, Block]) -> None:
    """One shell command of a README block is valid as copied (see the module's docstring)."""
    prog, args = cmd.argv[0], cmd.argv[1:]
    line = shlex.join(cmd.argv)
    if prog.startswith("kcfed-"):
        assert prog in scripts(), f"{line}: {prog} is not a console script of pyproject.toml"
        assert cli_parse(prog, args), f"{line}: runs no command"
    elif prog == "make":
        r = subprocess.run(["make", "-n", "-C", str(REPO), *args], capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 0, f"{line}: {r.stderr.strip()}"
    elif prog in PYTHON:
        if args[:2] == ["-m", "pytest"]:
            paths = [a.split("::")[0] for a in args[2:] if not a.startswith("-")
                     and not re.match(r"^(slow|not)\b", a)]
            missing = [p for p in paths if not (REPO / p).exists()]
            assert not missing, f"{line}: no {missing}"
        elif args and args[0] == "-m":
            assert importlib.util.find_spec(args[1]) is not None, f"{line}: no module {args[1]}"
        else:
            assert args and (args[0] in files or (REPO / args[0]).is_file()), (
                f"{line}: {args[0] if args else 'no script'} is neither a file block nor a file")
    elif "/" in prog:
        path = REPO / prog
        assert path.is_file() and path.stat().st_mode & 0o111, f"{line}: {prog} not executable"
    else:
        assert prog in BUILTINS or shutil.which(prog), f"{line}: {prog} is not on PATH"


# -- python file blocks named by a command: built as the CLI builds them, run in-process --------
def _app_specs(blocks: list[Block], files: dict[str, Block]) -> Iterator[tuple[str, str, list[str],
                                                                             Command]]:
    """(``--app`` or ``--strategy``, spec, its key=value args, command) of every command that
    names a module of a file block."""
    modules = {p.removesuffix(".py").replace("/", ".") for p in files}
    for b in shell_blocks(blocks):
        for cmd in parse_commands(b.code):
            a = cmd.argv
            for flag, argflag in (("--app", "--app-arg"), ("--strategy", "--strategy-arg")):
                if flag in a[:-1]:
                    spec = a[a.index(flag) + 1]
                    if spec.partition(":")[0] in modules:
                        kv = [a[i + 1] for i, x in enumerate(a[:-1]) if x in (argflag, "-a")]
                        yield flag, spec, kv, cmd


def _run_in_memory(strategy: Any, clients: dict[str, Any]) -> list[dict[str, Any]]:
    from kcfed.client import handle_task
    from kcfed.server import MemoryTransport, RoundEngine

    t = MemoryTransport()
    for cid, c in clients.items():
        t.add_client(cid, lambda task, c=c, cid=cid: handle_task(c, task, cid))
    records: list[dict[str, Any]] = []
    RoundEngine(strategy, t, num_rounds=2, min_clients=len(clients), round_timeout=10,
                join_timeout=5, on_record=records.append).run()
    return [r for r in records if r.get("event") == "round"]


class _Plain:
    """A minimal client for exercising a README strategy when the README has no client."""

    def get_parameters(self, config: dict[str, Any]) -> dict[str, Any]:
        import numpy as np

        return {"w": np.zeros(3, np.float32)}

    def fit(self, parameters: dict[str, Any], config: dict[str, Any]) -> Any:
        return {k: v + 1 for k, v in parameters.items()}, 10, {"train_loss": 0.5}

    def evaluate(self, parameters: dict[str, Any], config: dict[str, Any]) -> Any:
        return 0.5, 10, {"accuracy": 0.5}


def exercise(blocks: list[Block], where: Path) -> list[str]:
    """Build every client and strategy a README command names from a file block and run two
    rounds with it in-process; returns what was exercised."""
    from kcfed.cli.common import parse_pairs
    from kcfed.client.cli import load_app
    from kcfed.server import FedAvg
    from kcfed.server.strategy import load_strategy

    def build(spec: str, data: Path, kv: list[str]) -> Any:
        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err):
                return load_app(spec, data, dict(parse_pairs(kv, "--app-arg")))
        except (SystemExit, typer.Exit):  # the CLI's one-line error
            raise AssertionError(err.getvalue().strip() or f"--app {spec}: refused") from None

    files = file_blocks(blocks)
    done = []
    specs = list(_app_specs(blocks, files))
    client_specs = [(s, kv, c) for f, s, kv, c in specs if f == "--app"]
    for flag, spec, kv, cmd in specs:
        where_data = where / "factory1"
        write_synthetic_factory(where_data, runs_per_state=2)
        line = shlex.join(cmd.argv)
        if flag == "--app":
            clients = {f"c{i}": build(spec, where_data, kv) for i in range(2)}
            strategy: Any = FedAvg(evaluate_every=1)
        else:
            strategy = load_strategy(spec, dict(parse_pairs(kv, "--strategy-arg")))
            clients = {f"c{i}": build(client_specs[0][0], where_data, []) if client_specs
                       else _Plain() for i in range(2)}
        try:
            rounds = _run_in_memory(strategy, clients)
        except Exception as exc:
            raise AssertionError(f"{line}: {type(exc).__name__}: {exc}") from None
        why = judge_rounds([kcfed_round(r) for r in rounds], 2, trains=False, expected=2)
        assert why is None, f"{line}: {why}"
        done.append(spec)
    return done


@pytest.fixture
def in_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """``tmp_path`` as the current folder and on ``sys.path``; modules imported from it are
    forgotten afterwards."""
    before = set(sys.modules)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        yield tmp_path
    finally:
        for name in set(sys.modules) - before:
            mod = sys.modules.get(name)
            where = [str(getattr(mod, "__file__", None) or ""),
                     *map(str, getattr(mod, "__path__", None) or [])]
            if any(w.startswith(str(tmp_path)) for w in where):
                del sys.modules[name]


# -- the parser of this test ----------------------------------------------------------------------
def test_blocks_and_commands_are_parsed_as_a_shell_and_markdown_would() -> None:
    md = ("x\n```bash federation\na --x 1 \\\n   --y 'two words' &  # note\nb; c && d\n```\n"
          "  ~~~python\n  # pkg/m.py\n  x = 1\n  ~~~\n```\n+--+\n```\n")
    a, b, c = parse_blocks(md)
    assert (a.lang, a.tags, a.line) == ("bash", {"federation"}, 2)
    assert (b.lang, b.path, b.code) == ("python", "pkg/m.py", "# pkg/m.py\nx = 1")
    assert c.lang == ""
    cmds = parse_commands(a.code)
    assert [(x.argv, x.background) for x in cmds] == [
        (["a", "--x", "1", "--y", "two words"], True), (["b"], False), (["c"], False),
        (["d"], False)]
    assert parse_commands("K=1 kcfed-x --a")[0].env == {"K": "1"}
    assert Block("bash", set(), 1, "# illustrative\nfoo").illustrative


def test_the_cli_check_catches_a_wrong_flag_a_wrong_type_and_a_missing_subcommand() -> None:
    assert cli_parse("kcfed-server", ["--rounds", "3", "--min-clients", "2"])
    for bad in (["--rounds", "three"], ["--no-such-flag"], ["base", "frobnicate"]):
        with pytest.raises(AssertionError, match="kcfed-server"):
            cli_parse("kcfed-server", bad)


# -- the README ---------------------------------------------------------------------------------
def test_every_block_says_what_it_is() -> None:
    blocks = readme_blocks()
    assert blocks, "README.md has no code blocks"
    for b in blocks:
        assert b.lang in PYTHON | SHELL | TEXT, (
            f"{b.name}: fence language {b.lang or '(none)'!r}: use python, bash or text")


def test_every_python_block_compiles() -> None:
    for b in readme_blocks():
        if b.lang in PYTHON and not b.illustrative:
            compile(b.code, b.name, "exec")


def test_every_shell_command_is_valid_as_copied() -> None:
    blocks = readme_blocks()
    files = file_blocks(blocks)
    checked = 0
    for b in shell_blocks(blocks):
        for cmd in parse_commands(b.code):
            try:
                check_command(cmd, files)
            except AssertionError as exc:
                raise AssertionError(f"{b.name}: {exc}") from None
            checked += 1
    assert checked


def test_python_scripts_run_as_copied(in_tmp: Path) -> None:
    blocks = readme_blocks()
    write_files(file_blocks(blocks), in_tmp)
    for b in blocks:
        if b.lang in PYTHON and not b.path and not b.illustrative:
            r = subprocess.run([sys.executable, "-c", b.code], cwd=in_tmp, capture_output=True,
                               text=True, timeout=60)
            assert r.returncode == 0, f"{b.name}:\n{r.stderr[-2000:]}"


def test_python_file_blocks_named_by_commands_run_in_process(in_tmp: Path) -> None:
    blocks = readme_blocks()
    write_files(file_blocks(blocks), in_tmp)
    exercise(blocks, in_tmp)


def test_a_broken_readme_block_fails_these_checks(in_tmp: Path) -> None:
    """The checks fail when a block stops running: a client module that lost its factory, a
    misspelt flag, a value of the wrong type, a script that is not there."""
    blocks = readme_blocks()
    files = file_blocks(blocks)
    apps = [spec for flag, spec, _, _ in _app_specs(blocks, files) if flag == "--app"]
    assert apps, "README.md has no command running a client of its own file blocks"
    module, _, factory = apps[0].partition(":")
    block = files[module.replace(".", "/") + ".py"]
    block.code += f"\ndel {factory}\n"
    write_files(files, in_tmp)
    with pytest.raises(AssertionError, match=f"{re.escape(factory)}"):
        exercise(blocks, in_tmp)
    for bad_args in (["--rounds", "thirty"], ["--min-client", "2"]):
        with pytest.raises(AssertionError):
            check_command(Command(["kcfed-server", *bad_args]), files)
    with pytest.raises(AssertionError):
        check_command(Command(["python", "no_such_script.py"]), files)


# -- federations, for real ------------------------------------------------------------------------
def _federation_blocks() -> list[Block]:
    return [b for b in shell_blocks(readme_blocks()) if "federation" in b.tags]


#: ``python script.py args`` as run from the README, with kcfed's log lines (INFO) on stderr so a
#: failure shows what each process was doing; the script runs as ``__main__`` with its argv.
_RUN_SCRIPT_WITH_LOGS = (
    "import logging, runpy, sys; logging.basicConfig(level=logging.INFO,"
    " format='%(asctime)s %(name)s %(levelname)s %(message)s');"
    " sys.argv = sys.argv[1:]; runpy.run_path(sys.argv[0], run_name='__main__')"
)


def test_there_is_a_federation_block_to_run() -> None:
    assert _federation_blocks(), "README.md has no ```bash federation block"


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("line", [b.line for b in _federation_blocks()])
def test_federation_blocks_run_for_real(line: int, fed: Federation) -> None:
    blocks = readme_blocks()
    block = next(b for b in blocks if b.line == line)
    files = file_blocks(blocks)
    work = fed.workdir
    ports = {p: str(free_port()) for p in {m.group(2) for m in ENDPOINT.finditer(
        block.code + "".join(b.code for b in files.values()))}}
    write_files(files, work, ports)
    cmds = parse_commands(_with_ports(block.code, ports))
    made = 0
    for cmd in cmds:
        a = cmd.argv
        folders = [a[i + 1] for i, x in enumerate(a[:-1]) if x in ("--data", "-d")]
        folders += [x for x in a[1:] if FACTORY.match(x) and x not in folders]
        for f in folders:
            if not (work / f / "manifest.json").exists():
                write_synthetic_factory(work / f, runs_per_state=4, seed=made)
                made += 1
    scr = scripts()
    procs = []
    for i, cmd in enumerate(cmds):
        prog, args = cmd.argv[0], cmd.argv[1:]
        if prog in scr:
            mod, _, fn = scr[prog].partition(":")
            argv = ["-c", f"import sys; sys.argv[0] = {prog!r}; from {mod} import {fn}; {fn}()",
                    *args]
        else:
            assert prog in PYTHON, f"{block.name}: cannot run {prog} in a federation block"
            argv = ["-c", _RUN_SCRIPT_WITH_LOGS, *args]
        procs.append((shlex.join(cmd.argv), fed.spawn(f"cmd{i}", argv)))
    deadline = time.monotonic() + 540  # inside the test's own timeout, so the logs are shown
    while any(p.alive() for _, p in procs):  # the first failure fails at once (fed stops the rest)
        for text, p in procs:
            rc = p.popen.poll()
            assert rc in (None, 0), f"{block.name}: {text} exited {rc}:\n{p.output()[-3000:]}"
        if time.monotonic() > deadline:
            logs = "\n".join(f"--- {text} ({'running' if p.alive() else p.popen.returncode})\n"
                             f"{p.output()[-4000:]}" for text, p in procs)
            pytest.fail(f"{block.name}: still running after 540 s\n{logs}")
        time.sleep(0.2)
    for text, p in procs:
        assert p.popen.returncode == 0, f"{block.name}: {text} exited {p.popen.returncode}"
    metrics = list(work.rglob("metrics.jsonl"))
    assert metrics, f"{block.name}: no metrics.jsonl written"
    clients = sum(max(1, c.argv.count("--data") + c.argv.count("-d"))
                  if c.argv[0] == "kcfed-client" else
                  int(c.argv[0] in PYTHON and any(FACTORY.match(x) for x in c.argv[1:]))
                  for c in cmds)
    for m in metrics:
        rounds = [json.loads(x) for x in m.read_text().splitlines() if x.strip()]
        rounds = [r for r in rounds if r.get("event") == "round"]
        why = judge_rounds([kcfed_round(r) for r in rounds], clients, trains=False)
        assert why is None, f"{block.name}: {m.relative_to(work)}: {why}"
