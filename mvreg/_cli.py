"""Command-line plumbing shared by ``mvreg.register``, ``mvreg.evaluate`` and ``mvreg.simulate``: the
``--device`` check, ``--config`` files and terminal progress lines."""

from __future__ import annotations

import argparse
import re
import sys
import time
from typing import Any

import torch

__all__ = [
    "HelpFormatter",
    "Progress",
    "add_device_option",
    "add_run_options",
    "argv_with_config",
    "parse_and_run",
    "parse_device",
    "quiet_warp_on_cpu",
]


class HelpFormatter(argparse.HelpFormatter):
    """``--help`` with each option's default said once: appended as ``(default: X)`` unless the help already
    says its default, and never for required options, flags, or options whose default is unset (``None``)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if (
            "default" in text.lower()
            or action.required
            or action.default is None
            or action.default is argparse.SUPPRESS
            or action.nargs == 0  # store_true / store_false flags: the flag's absence is the default
            or not action.option_strings
        ):
            return text
        return text + " (default: %(default)s)"


def add_device_option(group, default: str = "auto") -> None:
    """``--device``, as every command declares it (checked by :func:`parse_device`)."""
    group.add_argument("--device", default=default, help="auto, cpu, cuda or cuda:K")


def add_run_options(group, parser: argparse.ArgumentParser, section: str) -> None:
    """The options every registration-running command shares, declared once: ``--device``, ``--threads`` and
    ``--progress`` on ``group``, and ``--config`` (a file of options, read under ``[section]``) on ``parser``."""
    add_device_option(group)
    group.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    group.add_argument(
        "--progress",
        choices=("auto", "on", "off"),
        default="auto",
        help="progress lines on stderr (auto: only on a terminal)",
    )
    parser.add_argument(
        "--config",
        metavar="FILE",
        help=f"TOML, YAML or JSON file of options (option = value, top level or under [{section}]); "
        "options given on the command line win",
    )


def parse_device(name: str) -> torch.device:
    """``--device`` → ``torch.device``: ``"auto"`` (CUDA if available, else CPU), ``"cpu"``, ``"cuda"`` or
    ``"cuda:K"``; anything else, or CUDA without CUDA, is a ``ValueError`` naming the value (as
    ``mvreg.train``). On the CPU, Warp is initialised here, quietly (:func:`quiet_warp_on_cpu`)."""
    name = str(name).strip()
    if name == "auto":
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    elif not (name in ("cpu", "cuda") or re.fullmatch(r"cuda:\d+", name)):
        raise ValueError(f"--device must be 'auto', 'cpu', 'cuda' or 'cuda:K', got {name!r}")
    elif name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {name} requested but CUDA is not available to torch")
    else:
        device = torch.device(name)
    quiet_warp_on_cpu(device)
    return device


def quiet_warp_on_cpu(device: torch.device | str) -> None:
    """A command run on the CPU (the user asked for it, or there is no GPU) initialises Warp now, without the
    ``Warp CUDA warning: Could not find or load the NVIDIA CUDA driver`` line Warp prints on a machine with
    no CUDA driver: there it would only alarm. Anywhere else Warp initialises at the first render, as
    usual."""
    if str(device) == "cpu" or not torch.cuda.is_available():
        import warp_drr

        warp_drr.init_warp(quiet_missing_driver=True)


def parse_and_run(parser: argparse.ArgumentParser, argv: list[str] | None, command: str, run):
    """Parse ``argv`` (with its ``--config`` file, section ``command``) and call ``run(args)``.

    Returns ``(args, result)``, or ``(args, None)`` after printing ``mvreg.<command>: error: ...`` for bad input
    (a missing file, an invalid value, a missing optional package) — the caller then exits with status 2.
    """
    try:
        argv = argv_with_config(parser, argv, command)
    except (FileNotFoundError, ValueError) as exc:
        print(f"mvreg.{command}: error: {exc}", file=sys.stderr)
        return None, None
    args = parser.parse_args(argv)
    try:
        return args, run(args)
    except (FileNotFoundError, ValueError, ImportError) as exc:
        print(f"mvreg.{command}: error: {exc}", file=sys.stderr)
        return args, None


def argv_with_config(parser: argparse.ArgumentParser, argv: list[str] | None, section: str) -> list[str]:
    """The command line with the options of a ``--config`` file (TOML, YAML or JSON) put in front of it, so
    that precedence is defaults < config file < command line and argparse checks every value.

    The file holds ``option = value`` pairs, top level or under a ``[section]`` table (``[register]``,
    ``[evaluate]``), named like the long options with ``-`` or ``_`` (``iterations = 200``, ``images =
    ["a.npy", "b.npy"]``, ``levels = [4, 2, 1]`` or ``"4,2,1"``, ``no_log = true``). Where the command has
    registration settings (``--set``), a table of them sets them as ``--set`` does, below the command line's
    flags and ``--set``: ``[register.local.optimizer]`` with ``lr_rot = 0.002`` is ``local.optimizer.lr_rot =
    0.002``.

    Raises:
        ValueError: the file is missing or unreadable, or names an option the command does not have, or a
            value of the wrong kind (a list for a one-value option, a non-boolean for a flag).
    """
    from .training_config import load_config_file

    argv = list(sys.argv[1:] if argv is None else argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config")
    known, _ = pre.parse_known_args(argv)
    if known.config is None:
        return argv
    path = known.config
    data: dict[str, Any] = load_config_file(path)
    if isinstance(data.get(section), dict):
        data = data[section]
    actions = {a.dest: a for a in parser._actions if a.option_strings and a.dest not in ("help", "config")}
    front: list[str] = []
    for key, value in data.items():
        dest = str(key).replace("-", "_")
        if isinstance(value, dict) and "register_file_set" in actions:  # a table of registration settings
            front += [a for path, v in _setting_paths(value, f"{key}.") for a in ("--file-set", f"{path}={v}")]
            continue
        if dest not in actions:
            raise ValueError(
                f"{path}: {parser.prog} has no option {key!r}; options: {', '.join(sorted(actions))}"
            )
        action = actions[dest]
        flag = max(action.option_strings, key=len)
        if action.nargs == 0:  # store_true / store_const flags
            if not isinstance(value, bool):
                raise ValueError(f"{path}: {key} is a flag: true or false, got {value!r}")
            if value:
                front.append(flag)
            continue
        if isinstance(value, bool):
            raise ValueError(f"{path}: {key} takes a value, not {value!r}")
        if action.nargs in ("+", "*"):
            values = value if isinstance(value, list) else [value]
            front += [flag, *(str(v) for v in values)]
        elif isinstance(value, list):
            if action.type is not None:
                raise ValueError(f"{path}: {key} takes one value, got the list {value!r}")
            front += [flag, ",".join(str(v) for v in value)]  # comma lists: --levels 4,2,1
        elif isinstance(value, dict):
            raise ValueError(f"{path}: {key} takes a value, got a table")
        else:
            front += [flag, str(value)]
    return front + argv


def _setting_paths(table: dict, prefix: str):
    """``(dotted path, value)`` pairs of a nested table of settings; a list as ``a,b,c`` (``levels = [4, 2,
    1]``), a table in a list as ``factor:share:lr`` (``levels = [{factor = 4, share = 6, lr = 1}, ...]``)."""
    for key, value in table.items():
        if isinstance(value, dict):
            yield from _setting_paths(value, f"{prefix}{key}.")
            continue
        if isinstance(value, list):
            value = ",".join(
                ":".join(str(v[k]) for k in ("factor", "share", "lr") if k in v) if isinstance(v, dict) else str(v)
                for v in value
            )
        elif isinstance(value, bool):
            value = str(value).lower()
        yield f"{prefix}{key}", value


class Progress:
    """Progress lines for a long loop, at most one per ``every_s`` seconds, written only to a terminal.

    Called as ``progress(done, total, similarity)`` by :func:`mvreg.register.register` after each iteration
    (``similarity``: ``(G, N)`` tensor of the views' current similarities). ``label`` prefixes the line.

    Args:
        prog: the command's name, e.g. ``"mvreg.register"``.
        mode: ``"auto"`` (lines only when ``stream`` is a terminal), ``"on"`` or ``"off"``.
        stream: where lines go (default ``sys.stderr``, so the result on stdout stays clean).
        every_s: the least time between lines, s.
    """

    def __init__(self, prog: str, mode: str = "auto", *, stream=None, every_s: float = 2.0):
        if mode not in ("auto", "on", "off"):
            raise ValueError(f"--progress must be auto, on or off, got {mode!r}")
        self.prog = prog
        self.stream = sys.stderr if stream is None else stream
        isatty = getattr(self.stream, "isatty", None)
        self.enabled = mode == "on" or (mode == "auto" and bool(isatty and isatty()))
        self.every_s = every_s
        self.label = ""
        self._t0 = time.perf_counter()
        self._last = -float("inf")

    def message(self, text: str) -> None:
        """One line, when enabled."""
        if self.enabled:
            print(f"[{self.prog}] {text}", file=self.stream, flush=True)

    def __call__(self, done: int, total: int, similarity: torch.Tensor | None = None) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last < self.every_s and done < total:
            return
        self._last = now
        text = f"{self.label + ': ' if self.label else ''}iteration {done}/{total}"
        if similarity is not None and similarity.numel():
            s = similarity.detach().float()
            text += f" | similarity mean {float(s.mean()):.4f}, min {float(s.min()):.4f}"
        self.message(f"{text} | {now - self._t0:.1f} s")
