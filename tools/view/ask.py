"""A module asks a person a question through central, and waits for the answer.

The questions and answers live on the blackboard (``tca.ask.<id>``, ``tca.answer.<id>``);
the code is the SDK's, :mod:`modules.ask` (a module asks with :meth:`modules.Module.ask`).
This module keeps the names the viewer, ``tca ask``/``tca answer`` and older code use:

    from tca.tools.view.ask import ask, answer, open_questions, questions

    with Module("planner") as m:
        door = ask(m, "Is the lab door open?", choices=["open", "closed"], timeout=300)
        # the same as m.ask("Is the lab door open?", choices=["open", "closed"], timeout=300)
"""
from __future__ import annotations

from tca.ask import (ANSWER_PREFIX, ASK_PREFIX, answer, ask, open_questions, post_question, questions,
                     wait_answer)

__all__ = ["ask", "post_question", "wait_answer", "open_questions", "questions", "answer",
           "ASK_PREFIX", "ANSWER_PREFIX"]
