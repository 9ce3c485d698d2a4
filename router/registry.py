"""What central knows: connected modules, defined messages, named formats, resources.

Pure data and bookkeeping; no zenoh here. The dispatcher (router/central.py) holds the
one lock that guards these objects.
"""
from __future__ import annotations

import re
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

from tca.blackboard.limits import short
from tca.errors import FormatError, Refused
from tca.formats import Format, FormatRegistry
from tca.protocol import CLASSES, key_handle

from .limits import MAX_CAPACITY, MAX_NAME_CHARS
from .transport import SlotCell

__all__ = ["MessageDef", "ModuleInfo", "Resource", "Registry", "NAME_RE"]

# a module's, message's or resource's name; \Z, not $: a newline at the end is not part of a name
NAME_RE = re.compile(rf"[A-Za-z_][A-Za-z0-9_.\-]{{0,{MAX_NAME_CHARS - 1}}}\Z")


@dataclass
class MessageDef:
    name: str
    cls: str
    code: int
    format_text: str
    reply_format_text: str
    format: Format | None
    reply_format: Format | None
    definer: str

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "class": self.cls, "format": self.format_text,
                "reply_format": self.reply_format_text, "defined_by": self.definer}


class Resource:
    """A named capacity at central; messages wait in ``queue`` (FIFO) until it is free.

    ``cell`` counts its slots: capacity, in use, handled, how many wait. The native fast
    lane (router/native) shares it, so change the queue only through :meth:`enqueue`,
    :meth:`dequeue` and :meth:`set_queue`, which tell the cell, and take slots through
    the cell's ``take_if_free`` / ``try_acquire`` / ``release``."""

    __slots__ = ("name", "owner", "cell", "queue", "_reserved_by", "deciding", "refused", "budget")

    def __init__(self, name: str, owner: str, capacity: int = 1, cell: Any = None, budget: Any = None) -> None:
        self.budget = budget  # router.limits.ByteBudget shared by all queues (bytes waiting), or None
        self.name = name
        self.owner = owner
        self.cell = cell if cell is not None else SlotCell(name, capacity)
        self.queue: deque = deque()
        self._reserved_by: str | None = None  # while set, only this module's messages start here
        self.deciding = False                 # a decision handler is choosing the next message
        self.refused = 0                      # messages refused because the queue was full

    @property
    def capacity(self) -> int:
        return self.cell.capacity

    @capacity.setter
    def capacity(self, n: int) -> None:
        self.cell.capacity = n

    @property
    def in_use(self) -> int:
        return self.cell.in_use

    @property
    def handled(self) -> int:
        return self.cell.handled

    @property
    def reserved_by(self) -> str | None:
        return self._reserved_by

    @reserved_by.setter
    def reserved_by(self, who: str | None) -> None:
        self._reserved_by = who
        self.cell.set_reserved(who is not None)

    def enqueue(self, job: Any) -> bool:
        """Queue ``job``; False (nothing queued) if its bytes do not fit the byte budget."""
        if self.budget is not None and not self.budget.take(len(job.payload)):
            return False
        self.queue.append(job)
        self.cell.set_queued(len(self.queue))
        return True

    def dequeue(self, job: Any) -> bool:
        """Take ``job`` out of the queue; False if it was not in it."""
        try:
            self.queue.remove(job)
        except ValueError:
            return False
        if self.budget is not None:
            self.budget.give(len(job.payload))
        self.cell.set_queued(len(self.queue))
        return True

    def set_queue(self, jobs: list) -> None:
        """Keep only ``jobs`` (a subset of the queue, in order)."""
        if self.budget is not None:
            self.budget.give(sum(len(j.payload) for j in self.queue) - sum(len(j.payload) for j in jobs))
        self.queue.clear()
        self.queue.extend(jobs)
        self.cell.set_queued(len(self.queue))

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "owner": self.owner, "capacity": self.capacity,
                "in_use": self.in_use, "queued": len(self.queue), "handled": self.handled,
                "reserved_by": self.reserved_by, "refused": self.refused}


@dataclass
class ModuleInfo:
    name: str
    instance: str
    pid: int = 0
    lang: str = ""
    handles: dict[str, str] = field(default_factory=dict)  # message name -> resource name
    connected_at: float = field(default_factory=time.time)
    key: str = ""
    querier: Any = None  # central's declared zenoh querier for tca/handle/<name>
    alive: bool = True
    in_flight: set = field(default_factory=set)             # jobs dispatched to it
    user: str = ""                                          # access-policy user (secured central)
    token: str = ""                                         # its session token (secured central)
    seen_alive: bool = False                                # its liveliness token is there (§14.5)
    defined: tuple[int, int, int] = (0, 0, 0)               # messages, formats, resources it registered

    def to_json(self, owned: list[Resource]) -> dict[str, Any]:
        return {"name": self.name, "instance": self.instance, "pid": self.pid, "lang": self.lang,
                "connected_at": self.connected_at, "handles": sorted(self.handles),
                "in_flight": len(self.in_flight), "resources": [r.to_json() for r in owned]}


class Registry:
    """Modules, messages, formats and resources, with the rules for registering them."""

    def __init__(self, new_cell: Callable[[str, int], Any] = SlotCell, queue_budget: Any = None) -> None:
        self.new_cell = new_cell  # a resource's slot counter (router/transport.py)
        self.queue_budget = queue_budget  # bytes waiting in all resource queues (router.limits.ByteBudget)
        self.formats = FormatRegistry()
        self.messages: dict[str, MessageDef] = {}
        self.modules: dict[str, ModuleInfo] = {}
        self.resources: dict[str, Resource] = {}
        # message name -> handling module names (one for query/inform, many for broadcast)
        self.handlers: dict[str, list[str]] = {}

    # -- definitions ----------------------------------------------------------
    def define(self, spec: dict[str, Any], definer: str) -> MessageDef:
        name = spec.get("name", "")
        if not isinstance(name, str) or not NAME_RE.match(name):
            raise Refused(f"module {definer!r}: bad message name {name!r} (letters, digits, _ . -)",
                          module=definer)
        cls = spec.get("class", "query")
        if cls not in CLASSES:
            raise Refused(f"module {definer!r}: message {name!r} has unknown class {cls!r}; "
                          f"known: {', '.join(CLASSES)}", msg=name, module=definer)
        ftext = spec.get("format") or ""
        rtext = spec.get("reply_format") or ""
        try:
            fmt = self.formats.compile(ftext) if ftext else None
            rfmt = self.formats.compile(rtext) if rtext else None
        except FormatError as e:
            raise Refused(f"module {definer!r}: message {name!r}: {e}", msg=name, module=definer) from e
        old = self.messages.get(name)
        if old is not None:
            same = (old.cls == cls and (old.format.text if old.format else "") == (fmt.text if fmt else "")
                    and (old.reply_format.text if old.reply_format else "") == (rfmt.text if rfmt else ""))
            if not same:
                raise Refused(
                    f"module {definer!r}: message {name!r} is already defined by {old.definer!r} as "
                    f"{old.cls} {old.format_text!r} -> {old.reply_format_text!r}; "
                    f"it cannot be redefined as {cls} {ftext!r} -> {rtext!r}", msg=name, module=definer)
            return old
        # canonical texts (PROTOCOL.md §5): describe, modules and error texts show one form
        mdef = MessageDef(name, cls, CLASSES[cls], fmt.text if fmt else "", rfmt.text if rfmt else "", fmt, rfmt,
                          definer)
        self.messages[name] = mdef
        return mdef

    def define_format(self, name: str, text: str, definer: str) -> None:
        if isinstance(name, str) and len(name) > MAX_NAME_CHARS:  # the format language has no bound on a name
            raise Refused(f"module {definer!r}: named format {short(name)} is {len(name):,} characters long, "
                          f"over central's limit of {MAX_NAME_CHARS}", module=definer)
        try:
            self.formats.define(name, text)
        except FormatError as e:
            raise Refused(f"module {definer!r}: named format {name!r}: {e}", module=definer) from e

    # -- modules ----------------------------------------------------------------
    def add_module(self, name: str, instance: str, pid: int = 0, lang: str = "") -> ModuleInfo:
        if not NAME_RE.match(name):
            raise Refused(f"bad module name {name!r} (letters, digits, _ . -)", module=name)
        cur = self.modules.get(name)
        if cur is not None and cur.instance == instance:
            return cur
        if cur is not None and cur.alive:
            raise Refused(f"a module named {name!r} is already connected (pid {cur.pid}); "
                          "module names must be unique", module=name)
        squat = self.resources.get(name)
        if squat is not None and squat.owner != name:  # another module's resource took this name
            if squat.queue or squat.in_use:
                raise Refused(f"module {name!r} cannot connect now: resource {name!r} of module {squat.owner!r} "
                              "has its name and is busy; it is released when idle", module=name)
            self._evict_resource(squat)
        info = ModuleInfo(name, instance, pid, lang, key=key_handle(name))
        self.modules[name] = info
        if name not in self.resources:
            self.resources[name] = Resource(name, name, 1, self.new_cell(name, 1), self.queue_budget)
        return info

    def set_resource(self, module: str, name: str, capacity: int) -> Resource:
        if not isinstance(name, str) or not NAME_RE.match(name):
            raise Refused(f"module {module!r}: bad resource name {short(name)} (at most {MAX_NAME_CHARS} letters, "
                          "digits, _ . -, not starting with a digit)", module=module)
        if not 1 <= capacity <= MAX_CAPACITY:
            raise Refused(f"module {module!r}: resource {name!r} capacity must be from 1 to {MAX_CAPACITY}, "
                          f"got {capacity}", module=module)
        res = self.resources.get(name)
        if res is not None and res.owner != module:
            raise Refused(f"module {module!r}: resource {name!r} belongs to {res.owner!r}", module=module)
        if name != module and name in self.modules:
            raise Refused(f"module {module!r}: resource {name!r} would take the name of module {name!r} "
                          "(a module's own resource has its name)", module=module)
        if res is None:
            res = self.resources[name] = Resource(name, module, capacity, self.new_cell(name, capacity),
                                                  self.queue_budget)
        res.capacity = capacity
        return res

    def _evict_resource(self, res: Resource) -> None:
        """Take an idle resource away from its owner (its name belongs to a module that has
        come): the owner's messages bound to it move to the owner's own resource."""
        del self.resources[res.name]
        owner = self.modules.get(res.owner)
        if owner is not None:
            for msg, rname in list(owner.handles.items()):
                if rname == res.name:
                    owner.handles[msg] = owner.name

    def bind(self, module: str, mdef: MessageDef, resource: str | None) -> None:
        info = self.modules[module]
        rname = resource or module
        if rname not in self.resources:
            raise Refused(f"module {module!r}: message {mdef.name!r} names unknown resource {rname!r}",
                          msg=mdef.name, module=module)
        handlers = self.handlers.setdefault(mdef.name, [])
        if mdef.cls != "broadcast" and handlers and handlers != [module]:
            raise Refused(f"module {module!r}: message {mdef.name!r} is already handled by "
                          f"{handlers[0]!r}; a {mdef.cls} message has one handler",
                          msg=mdef.name, module=module)
        if module not in handlers:
            handlers.append(module)
        info.handles[mdef.name] = rname

    def remove_module(self, name: str) -> ModuleInfo | None:
        info = self.modules.pop(name, None)
        if info is None:
            return None
        info.alive = False
        if info.querier is not None:
            try:
                info.querier.undeclare()
            except Exception:  # the session is closing
                pass
            info.querier = None
        for msg in info.handles:
            hs = self.handlers.get(msg, [])
            if name in hs:
                hs.remove(name)
            if not hs:
                self.handlers.pop(msg, None)
        for rname in [r.name for r in self.resources.values() if r.owner == name]:
            del self.resources[rname]
        return info

    def resource_of(self, module: str, msg: str) -> Resource | None:
        """The resource on which ``module`` handles message ``msg`` (None if it is gone)."""
        info = self.modules.get(module)
        return self.resources.get(info.handles.get(msg, module)) if info is not None else None

    def owned_resources(self) -> dict[str, list[Resource]]:
        """Resources by owner, in one pass (not one pass per module: 10k modules)."""
        out: dict[str, list[Resource]] = {}
        for r in self.resources.values():
            out.setdefault(r.owner, []).append(r)
        return out

    def snapshot(self) -> dict[str, Any]:
        owned = self.owned_resources()
        return {
            "modules": [m.to_json(owned.get(m.name, [])) for m in self.modules.values()],
            "messages": [dict(m.to_json(), handlers=list(self.handlers.get(m.name, [])))
                         for m in self.messages.values()],
            "formats": {n: self.formats.text(n) for n in self.formats.names()},
        }
