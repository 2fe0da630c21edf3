"""Every example runs (issue 37): the ```python and ```bash blocks of README.md and docs/**/*.md.

Each block runs in a scratch copy of the checkout (symlinks to the repository's top-level entries, a
`shared` link beside it), one scratch folder per documentation file, in the file's order. The rules for
authors are docs/writing-examples.md; this module implements them in small pieces the tests below use:

- collect_blocks(path) -> [Block]: the fenced blocks to run, with their markers (and rejected markers);
- substitute(code): the one table of rewrites applied to every block (SUBSTITUTIONS);
- make_scratch(folder) -> T/main: the scratch checkout;
- run_block(block, scratch) -> Result: runs one block there, with its time limit.

test_doc_example is one slow test per block, with ids like `README.md:14` (file and line of the
opening fence). The other tests are fast: they run the collector and the runner on small pages.
"""

from __future__ import annotations

import dataclasses
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import SHARED

ROOT = Path(__file__).resolve().parents[1]
RUN_LANGS = ("python", "bash")  # every other fence language (text, console, json, toml, sh, ...) is not run
DEFAULT_TIMEOUT_S = 600.0
GUARD = "TOPICFM_DOC_EXAMPLE"  # set to the block's id while it runs: a block that runs pytest does not recurse
# top-level entries the scratch checkout does not link: git's folder and generated ones
NOT_LINKED = {".git", "runs", "out", "site", "build", "dist", ".pytest_cache", ".ruff_cache", "__pycache__"}
NOT_LINKED |= {".benchmarks"}  # pytest-benchmark's
TAIL_LINES = 40

# The documented substitutions (docs/writing-examples.md lists them), applied in order to every block.
# Each is (what it does, pattern, replacement). Dropped lines become empty lines, so line k of the script
# that runs is still line k of the block.
_PIP = r"(?:python3?[ \t]+-m[ \t]+)?pip3?[ \t]+install\b"
SUBSTITUTIONS = [
    (
        "`pip install ... && REST` becomes `REST` (the package is already installed)",
        re.compile(rf"^(?P<indent>[ \t]*){_PIP}[^\n]*?&&[ \t]*", re.M),
        r"\g<indent>",
    ),
    (
        "a line that is only `pip install ...` (a trailing `# comment` included) is dropped",
        re.compile(rf"^[ \t]*{_PIP}[^\n]*$", re.M),
        "",
    ),
]

_OPEN = re.compile(r"^(?P<indent> *)(?P<fence>`{3,}|~{3,})(?P<info>.*)$")
_LOOKS_LIKE_MARKER = re.compile(r"^\s*<!--\s*examples?\b", re.I)
_MARKER = re.compile(r"^\s*<!--\s*example:\s*(?P<body>.*?)\s*-->\s*$")
_SKIP = re.compile(r"skip\s*\((?P<reason>.*\S.*)\)")
_TIMEOUT = re.compile(r"timeout\s+(?P<seconds>\d+(?:\.\d+)?)")
MARKER_FORMS = "<!-- example: skip (REASON) --> or <!-- example: timeout SECONDS -->"


@dataclasses.dataclass(frozen=True)
class Block:
    """One fenced block: `line` is the opening fence's (1-based), `code` the lines between the fences
    (less the fence's indentation). `error` is set for a block (or a stray marker) that is rejected."""

    file: str
    line: int
    lang: str
    code: str
    markers: dict = dataclasses.field(default_factory=dict)  # {"skip": reason, "timeout": seconds}
    error: str | None = None

    @property
    def id(self) -> str:
        return f"{self.file}:{self.line}"


@dataclasses.dataclass
class Result:
    status: str  # "passed" | "failed" | "skipped" | "error" (a rejected block: it did not run)
    block: Block
    reason: str = ""
    command: list = dataclasses.field(default_factory=list)
    cwd: str = ""
    code: str = ""  # what ran (after substitution)
    returncode: int | None = None
    seconds: float = 0.0
    stdout: str = ""
    stderr: str = ""

    def report(self) -> str:
        """What a failing test shows: the block, the command, the code that ran and the output's tails."""
        b = self.block
        head = f"{b.id} ({b.lang or 'marker'} block) {self.status}: {self.reason}"
        if not self.command:
            return head
        numbered = "\n".join(f"{b.line + k:5d}  {text}" for k, text in enumerate(self.code.splitlines(), 1))
        return "\n".join(
            [
                head,
                f"command: {' '.join(self.command)}",
                f"cwd: {self.cwd}  ({self.seconds:.1f} s)",
                f"--- the block as it ran (numbered by the lines of {b.file}) ---",
                numbered,
                f"--- stdout (last {TAIL_LINES} lines) ---",
                _tail(self.stdout),
                f"--- stderr (last {TAIL_LINES} lines) ---",
                _tail(self.stderr),
            ]
        )


def _tail(text: str) -> str:
    return "\n".join(text.splitlines()[-TAIL_LINES:])[-6000:]


# ---------------------------------------------------------------- collecting


def doc_files(root: Path = ROOT) -> list[Path]:
    """README.md and every docs/**/*.md, in a fixed order."""
    files = [root / "README.md"] if (root / "README.md").is_file() else []
    return files + sorted((root / "docs").rglob("*.md"))


def parse_marker(body: str) -> tuple[str, object]:
    """("skip", reason) or ("timeout", seconds) from the text of `<!-- example: BODY -->`; ValueError else."""
    if m := _SKIP.fullmatch(body):
        return "skip", m["reason"].strip()
    if m := _TIMEOUT.fullmatch(body):
        if float(m["seconds"]) <= 0:
            raise ValueError(f"timeout must be positive: {body!r}")
        return "timeout", float(m["seconds"])
    if re.match(r"skip\b", body):
        raise ValueError(f"skip needs a reason in parentheses: {body!r} (<!-- example: skip (REASON) -->)")
    raise ValueError(f"unknown marker {body!r} (known: {MARKER_FORMS})")


def _closes(text: str, fence: str) -> bool:
    stripped = text.strip()
    return len(stripped) >= len(fence) and set(stripped) == {fence[0]}


def _language(info: str) -> str:
    words = info.strip().split()
    return words[0].strip("{}.").lower() if words else ""


def collect_blocks(path: Path, name: str | None = None) -> list[Block]:
    """The python and bash blocks of a markdown file, with their markers, plus a rejected Block (error set)
    for every marker problem: an unknown or malformed marker, a marker not directly above an opening fence,
    a marker above a block that is not run, a fence never closed. `name` (default: the path relative to
    the repository) is the file part of the blocks' ids."""
    if name is None:
        path = Path(path)
        name = path.resolve().relative_to(ROOT).as_posix() if path.resolve().is_relative_to(ROOT) else str(path)
    lines = Path(path).read_text(encoding="utf-8").splitlines()
    blocks: list[Block] = []
    pending: list[tuple[int, str]] = []  # (line, text) of the marker lines just above the current line

    def stray(line_no: int, why: str) -> Block:
        return Block(name, line_no, "", "", error=f"marker on line {line_no}: {why}")

    i = 0
    while i < len(lines):
        text, line_no = lines[i], i + 1
        opened = _OPEN.match(text)
        if opened and not (opened["fence"][0] == "`" and "`" in opened["info"]):
            fence, indent, lang = opened["fence"], len(opened["indent"]), _language(opened["info"])
            end = next((j for j in range(i + 1, len(lines)) if _closes(lines[j], fence)), None)
            body = lines[i + 1 : len(lines) if end is None else end]
            code = "".join(_dedent(t, indent) + "\n" for t in body)
            markers, problems = {}, []
            for m_line, m_text in pending:
                m = _MARKER.match(m_text)
                try:
                    if m is None:
                        raise ValueError(f"malformed marker {m_text.strip()!r} (write {MARKER_FORMS})")
                    key, value = parse_marker(m["body"])
                    if key in markers:
                        raise ValueError(f"a second {key} marker")
                    markers[key] = value
                except ValueError as e:
                    problems.append(f"line {m_line}: {e}")
            if end is None:
                problems.append(f"the {fence} fence is never closed (the rest of the file would be inside it)")
            if pending and lang not in RUN_LANGS:
                problems.append(f"markers apply to python and bash blocks only, not ```{lang or '(no language)'}")
            if lang in RUN_LANGS or problems:
                blocks.append(Block(name, line_no, lang, code, markers, "; ".join(problems) or None))
            pending = []
            i = len(lines) if end is None else end + 1
            continue
        if _LOOKS_LIKE_MARKER.match(text):
            pending.append((line_no, text))
        else:
            blocks += [stray(n, "not directly above an opening fence (nothing may come between)") for n, _ in pending]
            pending = []
        i += 1
    blocks += [stray(n, "not directly above an opening fence (nothing may come between)") for n, _ in pending]
    return sorted(blocks, key=lambda b: b.line)


def _dedent(text: str, indent: int) -> str:
    """Up to `indent` leading spaces removed (an indented fence's content, as CommonMark does)."""
    n = len(text) - len(text.lstrip(" "))
    return text[min(n, indent) :]


def substitute(code: str) -> str:
    for _, pattern, replacement in SUBSTITUTIONS:
        code = pattern.sub(replacement, code)
    return code


# ---------------------------------------------------------------- running


def make_scratch(folder: Path, root: Path = ROOT, shared: Path = SHARED) -> Path:
    """folder/main: a symlink to each top-level entry of `root` but NOT_LINKED (and *.egg-info); folder/shared:
    a link to `shared` when it exists, so `../shared` works from folder/main. Returns folder/main."""
    main = Path(folder) / "main"
    main.mkdir(parents=True)
    for entry in sorted(Path(root).iterdir()):
        if entry.name not in NOT_LINKED and not entry.name.endswith(".egg-info"):
            (main / entry.name).symlink_to(entry.resolve(), target_is_directory=entry.is_dir())
    if Path(shared).exists():
        (Path(folder) / "shared").symlink_to(Path(shared).resolve(), target_is_directory=True)
    return main


def _ci() -> bool:
    return os.environ.get("CI", "").lower() == "true"


def block_env(block: Block, scratch: Path) -> dict:
    """The test's own environment (JAX cache, XLA flags from conftest) with MPLBACKEND=Agg, this
    interpreter's bin folder first on PATH (so `python` and `topicfm-jax` are this installation's) and
    GUARD; without pytest's per-test and xdist variables, which would confuse a pytest the block runs."""
    env = {k: v for k, v in os.environ.items() if k != "PYTEST_CURRENT_TEST" and not k.startswith("PYTEST_XDIST")}
    env.update(MPLBACKEND="Agg", PYTHONUNBUFFERED="1", PWD=str(scratch), **{GUARD: block.id})
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    return env


def run_block(block: Block, scratch: Path, timeout: float | None = None) -> Result:
    """Runs `block` with cwd `scratch` (T/main of make_scratch): a python block as a file with
    sys.executable, a bash block with `bash -e -o pipefail`, within its time limit (the timeout marker,
    else `timeout`, else DEFAULT_TIMEOUT_S). Processes it leaves running are killed when it ends."""
    if block.error:
        return Result("error", block, reason=block.error)
    if "skip" in block.markers:
        return Result("skipped", block, reason=block.markers["skip"])
    scratch = Path(scratch)
    code = substitute(block.code)
    if "../shared" in code and not (scratch.parent / "shared").exists():
        why = f"{block.id} reads ../shared and {SHARED} (the shared data folder beside the checkout) is missing"
        return Result("failed" if _ci() else "skipped", block, reason=why)
    limit = float(block.markers.get("timeout", timeout or DEFAULT_TIMEOUT_S))
    work = scratch.parent / ".examples"
    work.mkdir(exist_ok=True)
    stem = f"{re.sub(r'[^A-Za-z0-9_.-]', '_', block.file)}-{block.line}"
    if block.lang == "python":  # in the scratch checkout, so sys.path[0] is it (as in a REPL started there)
        script = scratch / f".example-{stem}.py"
        command = [sys.executable, str(script)]
    else:
        script = work / f"{stem}.sh"
        command = ["bash", "-e", "-o", "pipefail", str(script)]
    script.write_text(code, encoding="utf-8")
    out_path, err_path = work / f"{stem}.stdout", work / f"{stem}.stderr"
    start = time.monotonic()
    with open(out_path, "wb") as out, open(err_path, "wb") as err:
        proc = subprocess.Popen(
            command,
            cwd=scratch,
            env=block_env(block, scratch),
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=err,
            start_new_session=True,  # its own process group: whatever it starts can be ended with it
        )
        finished = _wait_exit(proc, limit)
        if not finished:
            _signal_group(proc, signal.SIGTERM)
            _wait_exit(proc, 10.0)
        _signal_group(proc, signal.SIGKILL)  # what is left of the group (background jobs of the block)
        rc = proc.wait()
    seconds = time.monotonic() - start
    result = Result(
        "passed",
        block,
        command=command,
        cwd=str(scratch),
        code=code,
        returncode=rc,
        seconds=seconds,
        stdout=out_path.read_text(errors="replace"),
        stderr=err_path.read_text(errors="replace"),
    )
    if not finished:
        result.status = "failed"
        result.reason = f"timed out after {limit:g} s (<!-- example: timeout SECONDS --> sets the limit)"
    elif rc != 0:
        result.status = "failed"
        result.reason = f"exit status {rc}" if rc > 0 else f"killed by signal {-rc}"
    return result


def _wait_exit(proc: subprocess.Popen, limit: float) -> bool:
    """Whether `proc` exited within `limit` s. Where the OS allows, it is left unreaped (a zombie), so its
    process group id cannot be reused before _signal_group has signalled the group."""
    deadline, pause = time.monotonic() + limit, 0.01
    while True:
        if hasattr(os, "waitid"):
            if os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None:
                return True
        elif proc.poll() is not None:
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(pause)
        pause = min(pause * 2, 0.2)


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


# ---------------------------------------------------------------- the documentation's blocks


def _collect_docs() -> dict[str, list[Block]]:
    return {b[0].file: b for b in (collect_blocks(p) for p in doc_files()) if b}


PAGES = _collect_docs()  # what README.md and docs/ hold when the tests are collected


@dataclasses.dataclass
class Page:
    scratch: Path
    ran: set = dataclasses.field(default_factory=set)  # lines of the blocks run in this scratch


@pytest.fixture(scope="module")
def page_scratch(tmp_path_factory):
    """One scratch checkout per documentation file, made when its first block runs."""
    pages: dict[str, Page] = {}

    def get(file: str) -> Page:
        if file not in pages:
            folder = tmp_path_factory.mktemp("doc_" + re.sub(r"\W", "_", file))
            pages[file] = Page(make_scratch(folder))
        return pages[file]

    return get


@pytest.mark.slow
@pytest.mark.parametrize("block", [pytest.param(b, id=b.id) for blocks in PAGES.values() for b in blocks])
def test_doc_example(block, page_scratch):
    if os.environ.get(GUARD):
        pytest.skip(f"inside the documentation example {os.environ[GUARD]}: examples do not run recursively")
    page = page_scratch(block.file)
    result = run_block(block, page.scratch)
    page.ran.add(block.line)
    if result.status == "skipped":
        pytest.skip(result.reason)
    if result.status != "passed":
        message = result.report()
        missed = [
            b.line
            for b in PAGES[block.file]
            if b.line < block.line and not b.error and "skip" not in b.markers and b.line not in page.ran
        ]
        if missed and result.status == "failed":
            message += (
                f"\nnote: the earlier blocks of {block.file} on lines {missed} did not run before it here "
                "(-k, or the file's tests split across xdist workers); it may need what they write"
            )
        pytest.fail(message, pytrace=False)


# ---------------------------------------------------------------- the collector and runner themselves

FENCES_PAGE = """\
Intro.

````markdown
<!-- example: skip (inside a fence: not a marker) -->
```python
raise SystemExit("a fence inside a longer fence is text")
```
````

<!-- example: timeout 30 -->
```python title="hello.py"
print("hello")
```

1. In a list:

   ```bash
   pip install -e ".[dev]"
   pip install -e . && echo installed   # the rest runs
     echo indented
   ```

~~~bash
echo tilde
~~~

```text
not run
```

```json
{"not": "run"}
```

<!-- example: skip (needs a GPU) -->
<!-- example: timeout 5 -->
```bash
nvidia-smi
```
"""


def test_collect_blocks_fences_markers_and_substitution(tmp_path):
    page = tmp_path / "page.md"
    page.write_text(FENCES_PAGE)
    blocks = collect_blocks(page, name="page.md")
    assert [(b.id, b.lang, b.error) for b in blocks] == [
        ("page.md:11", "python", None),
        ("page.md:17", "bash", None),
        ("page.md:23", "bash", None),
        ("page.md:37", "bash", None),
    ]
    hello, listed, tilde, gpu = blocks
    assert hello.code == 'print("hello")\n' and hello.markers == {"timeout": 30.0}
    # the list item's fence indentation (3 spaces) is removed, extra indentation kept
    expected = 'pip install -e ".[dev]"\npip install -e . && echo installed   # the rest runs\n  echo indented\n'
    assert listed.code == expected
    assert substitute(listed.code) == "\necho installed   # the rest runs\n  echo indented\n"
    assert tilde.code == "echo tilde\n" and tilde.markers == {}
    assert gpu.markers == {"skip": "needs a GPU", "timeout": 5.0}


def test_substitutions():
    assert substitute("pip install -e .\n") == "\n"  # dropped, the line numbers kept
    assert substitute('  python -m pip install -q "x>=1"  # note\necho hi\n') == "\necho hi\n"
    assert substitute('pip install -e ".[dev]" && topicfm-jax match a b\n') == "topicfm-jax match a b\n"
    assert substitute("echo pip install x\npipx install y\n") == "echo pip install x\npipx install y\n"


def test_substitution_table_is_documented():
    page = (ROOT / "docs" / "writing-examples.md").read_text()
    for what, _, _ in SUBSTITUTIONS:
        assert what in page, f"docs/writing-examples.md does not list the substitution {what!r}"


BAD_MARKERS_PAGE = """\
<!-- example: skipp (typo) -->
```bash
echo 1
```

<!-- example: skip -->
```bash
echo 2
```

<!-- example: skip (a blank line follows) -->

```bash
echo 3
```

<!-- example: timeout 30 -->
```text
not run
```

<!-- example timeout 30 -->
```python
print(5)
```

<!-- example: timeout 0 -->
```python
print(6)
```

```python
print("never closed")
"""


def test_collect_rejects_bad_markers(tmp_path):
    page = tmp_path / "bad.md"
    page.write_text(BAD_MARKERS_PAGE)
    found = {b.line: b for b in collect_blocks(page, name="bad.md")}
    assert sorted(found) == [2, 7, 11, 13, 18, 23, 28, 32]
    assert "unknown marker 'skipp (typo)'" in found[2].error and "line 1" in found[2].error
    assert "skip needs a reason" in found[7].error
    assert "line 11" in found[11].error and "not directly above" in found[11].error and found[11].lang == ""
    assert found[13].error is None and found[13].markers == {}  # the block itself runs
    assert "python and bash blocks only" in found[18].error and found[18].lang == "text"
    assert "malformed marker" in found[23].error
    assert "timeout must be positive" in found[28].error
    assert "never closed" in found[32].error
    for b in found.values():
        assert b.error is None or run_block(b, tmp_path).status == "error"


EXAMPLES_PAGE = """\
# A page

```python
from pathlib import Path
import sys
print("hello from", Path.cwd().name, sys.path[0] == str(Path.cwd()))
Path("hello.txt").write_text("written by the first block")
```

```python
from os import no_such_name
```

```bash
echo start
false | cat
echo never
```

<!-- example: skip (needs a GPU) -->
```bash
exit 1
```

<!-- example: skipp (typo) -->
```bash
echo typo
```

```bash
cat hello.txt
test -d topicfm_jax && test -f ../shared/marker && test ! -e runs
```
"""


@pytest.fixture
def scratch(tmp_path):
    shared = tmp_path / "shared_data"
    shared.mkdir()
    (shared / "marker").write_text("")
    return make_scratch(tmp_path / "T", shared=shared)


def test_runner_passes_fails_skips_and_rejects(tmp_path, scratch):
    page = tmp_path / "page.md"
    page.write_text(EXAMPLES_PAGE)
    good, broken_py, broken_sh, skipped, typo, later = collect_blocks(page, name="page.md")
    r = run_block(good, scratch)
    assert r.status == "passed", r.report()
    assert r.stdout == "hello from main True\n"
    assert (scratch / "hello.txt").is_file() and not (ROOT / "hello.txt").exists()

    r = run_block(broken_py, scratch)
    assert r.status == "failed" and r.returncode == 1
    report = r.report()
    assert report.startswith("page.md:10 (python block) failed: exit status 1")
    assert "ImportError" in report and "no_such_name" in report and sys.executable in report
    assert "   11  from os import no_such_name" in report  # numbered by the page's lines

    r = run_block(broken_sh, scratch)
    assert r.status == "failed" and r.returncode == 1
    assert r.stdout == "start\n"  # -e -o pipefail: `false | cat` ends the block
    assert r.report().startswith("page.md:14 (bash block) failed: exit status 1")
    assert "bash -e -o pipefail" in r.report()

    r = run_block(skipped, scratch)
    assert (r.status, r.reason, r.command) == ("skipped", "needs a GPU", [])

    r = run_block(typo, scratch)
    assert r.status == "error" and "unknown marker 'skipp (typo)'" in r.report() and r.command == []
    assert r.report().startswith("page.md:26 (bash block) error: line 25: unknown marker")

    r = run_block(later, scratch)  # same scratch: sees what the first block wrote, and the links
    assert r.status == "passed", r.report()
    assert r.stdout == "written by the first block"


def test_runner_time_limit_and_left_over_processes(tmp_path, scratch):
    page = tmp_path / "page.md"
    page.write_text(
        "<!-- example: timeout 1 -->\n```bash\necho started\nsleep 60\n```\n\n"
        "```bash\nsleep 60 &\necho $! > sleeper.pid\n```\n"
    )
    slow, leaves_one = collect_blocks(page, name="page.md")
    start = time.monotonic()
    r = run_block(slow, scratch)
    assert r.status == "failed" and "timed out after 1 s" in r.reason and r.stdout == "started\n"
    assert time.monotonic() - start < 15
    r = run_block(leaves_one, scratch)
    assert r.status == "passed", r.report()
    pid = int((scratch / "sleeper.pid").read_text())
    deadline = time.monotonic() + 5
    while _running(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _running(pid), "the block's background `sleep 60` is still running"


def _running(pid: int) -> bool:
    """Whether process `pid` runs (neither gone nor a zombie waiting for its new parent to reap it)."""
    if not Path("/proc/self/status").exists():
        pytest.skip("needs /proc")
    try:
        return "State:\tZ" not in Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False


def test_shared_missing_skips_locally_and_fails_under_ci(tmp_path, monkeypatch):
    main = make_scratch(tmp_path / "T", shared=tmp_path / "no_such_folder")
    assert not (main.parent / "shared").exists()
    block = Block("page.md", 3, "bash", "ls ../shared/data\n")
    monkeypatch.delenv("CI", raising=False)
    r = run_block(block, main)
    assert r.status == "skipped" and "../shared" in r.reason and "missing" in r.reason
    monkeypatch.setenv("CI", "true")
    assert run_block(block, main).status == "failed"


def test_scratch_layout(tmp_path):
    root = tmp_path / "repo"
    for d in ["topicfm_jax", "docs", "tests", ".git", "runs", "site", ".pytest_cache", "x.egg-info"]:
        (root / d).mkdir(parents=True)
    for f in ["README.md", "train.py", "pyproject.toml"]:
        (root / f).write_text("")
    shared = tmp_path / "shared"
    shared.mkdir()
    main = make_scratch(tmp_path / "T", root=root, shared=shared)
    assert main == tmp_path / "T" / "main"
    linked = sorted(p.name for p in main.iterdir())
    assert linked == ["README.md", "docs", "pyproject.toml", "tests", "topicfm_jax", "train.py"]
    assert all(p.is_symlink() and p.resolve() == root / p.name for p in main.iterdir())
    assert (main / ".." / "shared").resolve() == shared


def test_doc_files_and_ids():
    files = doc_files()
    assert files[0] == ROOT / "README.md" and ROOT / "docs" / "writing-examples.md" in files
    blocks = collect_blocks(ROOT / "docs" / "writing-examples.md")
    assert blocks and all(b.file == "docs/writing-examples.md" and b.id == f"{b.file}:{b.line}" for b in blocks)
    assert all(b.error is None for b in blocks)
