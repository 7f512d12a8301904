"""Every script's --help: it exits 0 at once (a benchmark or a study must not start), every flag says what
it does and its default, and the default it shows is the value the script runs with when the
flag is absent."""
import argparse
import dataclasses
import re
import runpy
import sys
from pathlib import Path

import pytest

import evaluate
import train
from run_scripts import run_scripts

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "studies"))
import detection_breakdown  # noqa: E402
import expert_plan  # noqa: E402
import failure_detection  # noqa: E402
import policy_oracle  # noqa: E402
import tau_rules  # noqa: E402

SCRIPTS = ["train.py", "evaluate.py"] + sorted(str(p.relative_to(ROOT)) for folder in ("benchmarks", "studies")
                                               for p in (ROOT / folder).glob("*.py"))  # studies/: STYLE.md 18
NO_DEFAULT = {("benchmarks/bench_foundations.py", "--only"),  # absent: every case
              ("benchmarks/bench_foundations.py", "--case")}  # internal: one case in a subprocess
PARSE_ARGS = {"train.py": train.parse_args,  # scripts that finish their arguments after argparse's parse:
              "evaluate.py": evaluate.parse_args,  # what runs is what their own parse_args returns
              "studies/detection_breakdown.py": detection_breakdown.parse_args,
              "studies/expert_plan.py": expert_plan.parse_args, "studies/policy_oracle.py": policy_oracle.parse_args,
              "studies/failure_detection.py": failure_detection.parse_args,
              "studies/tau_rules.py": tau_rules.parse_args}  # the last four: evaluate.parse_args with their defaults
EVALUATE_PARSER = ("evaluate.py", "studies/expert_plan.py", "studies/policy_oracle.py", "studies/failure_detection.py",
                   "studies/tau_rules.py")
ARGS_DATACLASS = {"train.py": train.Args, "evaluate.py": evaluate.Args}  # each flag a field of one dataclass
RESOLVED = {("studies/detection_breakdown.py", "--out")}  # shows '' and says what '' resolves to; checked
# against the parser's value


def flag_helps(text: str) -> dict:
    """{flag: its help text} from argparse's help output (an entry's first line holds the flags,
    then two or more spaces and the help, which may go on in more deeply indented lines)."""
    helps, current = {}, None
    for line in text.split("options:", 1)[1].splitlines():
        if re.match(r"^  -", line):
            invocation, _, rest = line.strip().partition("  ")
            current = re.findall(r"--[\w-]+", invocation)[-1]
            helps[current] = rest.strip()
        elif current and line.startswith("    "):
            helps[current] = (helps[current] + " " + line.strip()).strip()
    return helps


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict:
    """{script: the returncode, stdout and stderr of `python SCRIPT --help`}, all in one interpreter."""
    result = run_scripts([[script, "--help"] for script in SCRIPTS], tmp_path_factory.mktemp("help") / "runs.json")
    return dict(zip(SCRIPTS, result))


@pytest.mark.parametrize("script", SCRIPTS)
def test_help_lists_every_flag_with_its_meaning_and_default(script, runs):
    r = runs[script]
    assert r["returncode"] == 0, r["stderr"][-2000:]
    assert r["stdout"].startswith("usage:"), r["stdout"][:500]  # the help, and nothing run before it
    helps = flag_helps(r["stdout"])
    helps.pop("--help")
    assert helps, r["stdout"]
    for flag, text in helps.items():
        assert text, f"{script} {flag} has no help text"
        assert "default" in text or (script, flag) in NO_DEFAULT, f"{script} {flag} does not show its default: {text}"


class Parsed(Exception):
    """Raised in place of a script's parse_args, with the parser it was called on."""


def parser_of(script: str, monkeypatch) -> argparse.ArgumentParser:
    """The parser `python SCRIPT` builds: the script runs as __main__ in this interpreter and stops
    where it parses its arguments, before anything runs."""
    def stop(parser, args=None, namespace=None):
        raise Parsed(parser)

    with monkeypatch.context() as m:
        m.setattr(argparse.ArgumentParser, "parse_args", stop)
        m.setattr(sys, "path", list(sys.path))  # a benchmark or a study puts the root first
        m.setattr(sys, "argv", [str(ROOT / script)])
        try:
            runpy.run_path(str(ROOT / script), run_name="__main__")
        except Parsed as e:
            return e.args[0]
    raise AssertionError(f"{script} ran to its end without parsing its arguments")


def shown_defaults(help_text: str) -> list[str]:
    """Each default a flag's help shows: argparse's '(default: 4000)' and any written by hand."""
    return re.findall(r"\(default:? ([^()]*)\)", help_text)


@pytest.mark.parametrize("script", SCRIPTS)
def test_help_describes_the_script_in_whole_sentences(script, runs):
    """The description --help shows after the usage is whole (the docstring's first paragraph), not a
    first line cut mid-sentence."""
    description = runs[script]["stdout"].split("\n\n")[1]
    assert description.rstrip().endswith((".", "?")), description


def test_shown_defaults_are_read_from_the_help():
    assert shown_defaults("optimiser steps (paper: 300000) (default: 4000)") == ["4000"]
    assert shown_defaults("torch threads per case (default 2)") == ["2"]
    assert shown_defaults("names (default: Table 1's ten) (default: )") == ["Table 1's ten", ""]
    assert shown_defaults("the default is the committed reference run (default: reference/weights.pt)") == [
        "reference/weights.pt"]


@pytest.mark.parametrize("script", SCRIPTS)
def test_each_default_the_help_shows_is_the_value_the_script_uses(script, monkeypatch):
    """The help's '(default: X)' against the value of the flag's field when no flag is given: that
    of the script's own parse_args([]) where it builds its arguments further (train.py's and
    evaluate.py's Args, detection_breakdown.py's --out), else its parser's."""
    monkeypatch.setenv("COLUMNS", "1000")  # one line per help: a long default is not wrapped at a hyphen
    parser = parser_of(script, monkeypatch)
    helps = flag_helps(parser.format_help())
    parsed = vars(argparse.ArgumentParser.parse_args(parser, []))
    used = vars(PARSE_ARGS[script]([])) if script in PARSE_ARGS else parsed
    for action in parser._actions:
        flag = action.option_strings[-1]
        if flag == "--help" or (script, flag) in NO_DEFAULT:
            continue
        if flag == "--set" and script in EVALUATE_PARSER:  # its settings: 'NAME=its default: what it is' each
            shown = dict(re.findall(r"(\w+)=([^:;]*): ", helps[flag].split("what it is: ", 1)[1]))
            assert list(shown) == [f.name for f in evaluate.SETTINGS], helps[flag]
            for name, text in shown.items():
                assert text == str(used[name]), f"{script} --set {name}: the help shows {text!r}, the script uses " \
                                                f"{used[name]!r}"
            continue
        shown = shown_defaults(helps[flag])
        assert shown, f"{script} {flag} shows no default: {helps[flag]}"
        value = parsed[action.dest] if (script, flag) in RESOLVED else used[action.dest]
        for text in shown:
            assert text == str(value), f"{script} {flag}: the help shows {text!r}, the script uses {value!r}"


@pytest.mark.parametrize("script", sorted(ARGS_DATACLASS))
def test_no_flag_given_runs_with_the_args_dataclass_defaults(script):
    fields = dataclasses.fields(ARGS_DATACLASS[script])
    defaults = {f.name: f.default if f.default is not dataclasses.MISSING else f.default_factory() for f in fields}
    assert dataclasses.asdict(PARSE_ARGS[script]([])) == defaults
