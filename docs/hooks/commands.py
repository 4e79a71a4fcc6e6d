"""MkDocs hook: the command reference (commands.md), generated at each build from the
commands' own argparse `--help`, and a check that every repository path the pages name
exists.

A command is any module of the package that defines `def main(argv`: a new one appears
on the page without an edit here. All of them are imported in this one process (jax
once, after `runtime.configure()` as a command does) and run with `--help`, stdout
captured and argparse's SystemExit caught.
"""

import contextlib
import importlib
import io
import logging
import os
import pathlib
import re
import sys

from mkdocs.structure.files import File

REPO = pathlib.Path(__file__).resolve().parents[2]
PACKAGE = REPO / "lehpa_mjx"
PAGE = "commands.md"
DEFINES_MAIN = re.compile(r"^def main\(argv", re.MULTILINE)
# A path in backticks that starts at one of the repository's top folders, e.g.
# `experiments/results/best/curve.png`; `<rev>:path` names a path of an older commit.
REPO_PATH = re.compile(r"`((?:experiments|models|lehpa_mjx|tests|docs)/[^`\s<>{}*]*)`")
log = logging.getLogger("mkdocs.hooks.commands")


def command_modules() -> list[tuple[str, str]]:
    """(command, module) of every module that defines main(argv): the package's own
    commands first, then its subpackages' (`python -m lehpa_mjx.sim.model`, ...)."""
    found = []
    for path in PACKAGE.rglob("*.py"):
        if not DEFINES_MAIN.search(path.read_text()):
            continue
        parts = path.relative_to(REPO).with_suffix("").parts
        module = ".".join(parts)
        command = ".".join(parts[:-1] if parts[-1] == "__main__" else parts)
        found.append((command, module))
    return sorted(found, key=lambda cm: (cm[0].count("."), cm[0]))


def help_text(module_name: str, command: str) -> str:
    """What `python -m <command> --help` prints, in this process, at 100 columns."""
    module = importlib.import_module(module_name)
    out = io.StringIO()
    argv0, columns = sys.argv[0], os.environ.get("COLUMNS")
    sys.argv[0], os.environ["COLUMNS"] = f"python -m {command}", "100"
    try:
        with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
            module.main(["--help"])
    finally:
        sys.argv[0] = argv0
        if columns is None:
            os.environ.pop("COLUMNS")
        else:
            os.environ["COLUMNS"] = columns
    return out.getvalue().replace(str(REPO) + os.sep, "").rstrip()


def page() -> str:
    lines = [
        "# Command reference",
        "",
        "Every `python -m lehpa_mjx.<command>`, as its own `--help` gives it (this page is",
        "generated from the commands' argparse parsers at each `make docs`). Every command",
        "also takes `--verbose`; a wrong path, config or policy file is one `error: ...` line",
        "and exit code 2 ([Getting started](getting-started.md#output-and-errors)).",
        "",
    ]
    from lehpa_mjx.infra import runtime

    runtime.configure()  # as each command does before it imports jax and mujoco (quiet, headless)
    commands = command_modules()
    lines += [f"- [`{command}`](#{command.replace('.', '')})" for command, _ in commands]
    for command, module in commands:
        lines += ["", f"## {command}", "", "```text", help_text(module, command), "```"]
    return "\n".join(lines) + "\n"


def on_files(files, config):
    """Adds the generated command reference to the site's files."""
    files.append(File.generated(config, PAGE, content=page()))
    return files


def on_page_markdown(markdown, page, config, files):
    """Warns (a failure under --strict) on a backticked repository path that does not exist."""
    for path in REPO_PATH.findall(markdown):
        if not (REPO / path.rstrip("/")).exists():
            log.warning(f"{page.file.src_path}: `{path}` is not in the repository")
    return markdown
