"""Thread priorities on a shared host.

Linux keeps a nice value per thread, and a new thread inherits its creator's. The bulk work of a
process lowers its own thread's priority, so that on a busy host the work others wait for takes
a core first: an actor's step loop (``actor.step_nice``) yields to its weights and sender
threads and to the learner and the replay; the learner's prefetch threads
(``learner.prefetch_nice``) yield to the update, whose threads a decode would otherwise pause.
An unprivileged process can raise a nice value but never lower it again, so a lowered thread
keeps its value, and a thread it starts later inherits it.
"""

from __future__ import annotations

import logging
import os
import threading

log = logging.getLogger("tfd.cpu")


def nice_now() -> int:
    """The calling thread's nice value."""
    return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())


def lower_priority(base: int, by: int, what: str) -> None:
    """Make the calling thread's nice value ``base`` + ``by`` (at most 19), ``base`` being the
    value of the thread that set the work up; nothing if ``by`` is 0 or it is already there.
    A refusal is logged (``what`` names the thread) and the work goes on."""
    nice = min(base + by, 19)
    if by <= 0 or nice_now() >= nice:
        return
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except OSError as exc:
        log.warning("%s keeps its priority: nice %d refused (%s)", what, nice, exc)
    else:
        log.info("%s at nice %d", what, nice)
