"""TreeNode: the typed task tree Module.tree() answers; to_dict() is exactly the wire form."""
from __future__ import annotations

import json
from typing import Any

from tca.task_api import TreeNode, walk_trees


def _node(nid: int, name: str, state: str, parent: int = 0, children: list[Any] | None = None,
          **extra: Any) -> dict[str, Any]:
    d: dict[str, Any] = {"id": nid, "label": f"n{nid}", "key": f"k{nid}", "name": name, "class": "goal",
                         "state": state, "sender": "test", "module": "m", "parent": parent, "created": 1.5,
                         "retries": 0, "flags": {}, "intervals": {"planning": [1.0, 2.0],
                                                                  "achievement": [2.0, None]},
                         "waiting_on": "", **extra}
    d["children"] = children if children is not None else []
    return d


WIRE = _node(1, "root", "active", children=[
    _node(2, "a", "achieved", 1, [_node(4, "a.x", "achieved", 2, failure={"reason": "r"})]),
    _node(3, "b", "pending", 1),
])


def test_to_dict_is_the_wire_form_key_for_key() -> None:
    t = TreeNode.from_dict(WIRE)
    assert t.to_dict() == WIRE
    assert json.dumps(t.to_dict()) == json.dumps(WIRE)  # same keys in the same order


def test_typed_fields() -> None:
    t = TreeNode.from_dict(WIRE)
    assert (t.id, t.name, t.state, t.label, t.cls, t.parent, t.sender) == (1, "root", "active", "n1", "goal", 0, "test")
    assert [c.id for c in t.children] == [2, 3] and t.children[0].children[0].parent == 2


def test_walk_find_count() -> None:
    t = TreeNode.from_dict(WIRE)
    assert [n.id for n in t.walk()] == [1, 2, 4, 3]  # depth first, parents before children, in order
    assert t.count() == 4
    assert t.find(4) is not None and t.find(4).name == "a.x"  # type: ignore[union-attr]
    assert t.find("n3") is t.children[1]
    assert t.find(lambda n: n.get("failure") is not None) is t.children[0].children[0]
    assert t.find(99) is None
    two = [t, TreeNode.from_dict(_node(9, "other", "killed"))]
    assert [n.id for n in walk_trees(two)] == [1, 2, 4, 3, 9]


def test_reads_like_the_dict_it_came_from() -> None:
    t = TreeNode.from_dict(WIRE)
    assert t == WIRE and t["children"][0]["children"][0]["failure"] == {"reason": "r"}
    assert t["class"] == "goal" and t.get("failure") is None and "intervals" in t
    assert list(t) == list(WIRE) and len(t) == len(WIRE)


def test_shallow_children_stay_ids() -> None:
    shallow = _node(5, "s", "active", children=[6, 7])
    t = TreeNode.from_dict(shallow)
    assert t.children == () and t["children"] == [6, 7] and t.to_dict() == shallow
