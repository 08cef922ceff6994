"""Who answers the runner's questions: the technician at the console, ``--yes``, or an answers file."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Protocol

from benchctl.errors import InputError, RunAborted
from benchctl.procedure import Mounting

class Operator(Protocol):
    """Who answers the runner's questions."""

    def confirm_mounting(self, index: int, total: int, mounting: Mounting) -> bool:
        """True once the IMU is mounted as ``mounting.prompt`` says; False to abort the run."""

    def after_interrupt(self) -> str:
        """After Ctrl-C stopped the table: 'continue' (repeat the current mounting) or 'abort'."""


class AutoOperator:
    """``--yes``: confirms every mounting; an interrupt aborts (a signal from automation means stop)."""

    def confirm_mounting(self, index, total, mounting) -> bool:
        return True

    def after_interrupt(self) -> str:
        return "abort"


class ScriptedOperator:
    """Answers from a list (an answers file): 'yes' / 'abort' for prompts, 'continue' / 'abort' after Ctrl-C."""

    def __init__(self, answers: list[str], source: str = "answers"):
        self.answers = list(answers)
        self.source = source

    def _next(self, question: str, allowed: tuple[str, ...]) -> str:
        if not self.answers:
            raise RunAborted(f"{self.source}: no answer left for {question!r}; expected one of {', '.join(allowed)}")
        answer = self.answers.pop(0)
        if answer not in allowed:
            raise RunAborted(f"{self.source}: answer {answer!r} to {question!r}; expected one of {', '.join(allowed)}")
        return answer

    def confirm_mounting(self, index, total, mounting) -> bool:
        return self._next(f"mounting {index + 1}/{total}", ("yes", "abort")) == "yes"

    def after_interrupt(self) -> str:
        return self._next("after Ctrl-C", ("continue", "abort"))


def load_answers(path: str | Path) -> ScriptedOperator:
    """An answers file: a YAML list such as ``[yes, yes, abort]`` (YAML's bare yes reads as true)."""
    from benchctl.yamlpos import YamlDocument

    path = Path(path)
    doc = YamlDocument.from_file(path, InputError, what="answers file", max_bytes=1 << 16)
    if not isinstance(doc.data, list):
        raise doc.error((), "expected a list of answers (yes, abort, continue)")
    answers = []
    for i, item in enumerate(doc.data):
        word = {True: "yes", False: "abort"}.get(item, item) if isinstance(item, bool) else item
        if word not in ("yes", "abort", "continue"):
            raise doc.error((i,), f"expected yes, abort or continue, got {item!r}")
        answers.append(word)
    return ScriptedOperator(answers, str(path))


class ConsoleOperator:
    """A technician at the terminal."""

    def __init__(self, input_fn: Callable[[str], str] = input, write: Callable[[str], None] = print):
        self._input = input_fn
        self.write = write

    def input_fn(self, question: str) -> str:
        try:
            return self._input(question)
        except EOFError:
            raise RunAborted("no answer on standard input (end of input); use --yes or --answers FILE when "
                             "nobody is at the terminal") from None

    def confirm_mounting(self, index, total, mounting) -> bool:
        self.write(f"\nMounting {index + 1}/{total} ({mounting.name}): {mounting.prompt}")
        while True:
            answer = self.input_fn("Press Enter when mounted (or type 'abort'): ").strip().lower()
            if answer in ("", "y", "yes"):
                return True
            if answer in ("a", "abort", "q", "quit"):
                return False
            self.write("Please press Enter, or type 'abort'.")

    def after_interrupt(self) -> str:
        self.write("\nInterrupted: the table is stopped.")
        while True:
            answer = self.input_fn("Repeat this mounting ('c') or abort the run ('a')? ").strip().lower()
            if answer in ("c", "continue", "r", "repeat"):
                return "continue"
            if answer in ("a", "abort"):
                return "abort"
