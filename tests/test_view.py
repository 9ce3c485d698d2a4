"""`tca view`, questions for a person (`tca ask` / `tca answer`), and the page in a real browser.

The browser test drives Debian's headless Chromium through selenium against a real
central with toy modules: a goal appears, the person suspends it from the page, adds a
conflicting constraint and reads the rejection, and answers a module's question.
"""
from __future__ import annotations

import argparse
import json
import threading
import time
import urllib.error
import urllib.request
from typing import Any

import pytest

from tca.tools import procs


# -- toy modules ---------------------------------------------------------------------------------
def make_robot(module_factory, move_time: float = 1.5):
    robot = module_factory("robot")

    @robot.handler("move", cls="command", format="string")
    def move(where, ctx):
        end = time.monotonic() + move_time
        while time.monotonic() < end and not ctx.killed.is_set():
            time.sleep(0.01)

    @robot.handler("mission", cls="goal", format="string")
    def mission(where):
        for i in range(1, 5):
            robot.execute_command("move", f"{where}{i}")

    @robot.handler("range", format="{x: double, y: double}", reply_format="double")
    def range_to(p):
        return (p["x"] ** 2 + p["y"] ** 2) ** 0.5

    return robot.connect()


class Answerer(threading.Thread):
    """ask() on a thread, keeping what it returned or raised."""

    def __init__(self, module, question, **kw):
        super().__init__(daemon=True)
        self.m, self.q, self.kw = module, question, kw
        self.result: Any = None
        self.error: BaseException | None = None

    def run(self):
        from tca.tools.view.ask import ask

        try:
            self.result = ask(self.m, self.q, **self.kw)
        except BaseException as e:  # noqa: BLE001 (kept for the test to look at)
            self.error = e


def _one_open(m):
    from tca.tools.view.ask import open_questions

    qs = open_questions(m)
    return qs[0] if len(qs) == 1 else None


# -- questions through the blackboard -------------------------------------------------------------
def test_ask_and_answer_through_the_blackboard(central, module_factory):
    from tca.blackboard.errors import NotFound
    from tca.errors import Refused
    from tca.tools.view.ask import answer, open_questions, questions

    asker = module_factory("asker").connect()
    person = module_factory("person").connect()
    t = Answerer(asker, "Which cup should I fetch?", choices=["red", "blue"], timeout=20)
    t.start()
    procs.wait_for(lambda: _one_open(person) is not None, 10, "the question to be open")
    q = _one_open(person)
    assert q["question"] == "Which cup should I fetch?" and q["from"] == "asker"
    assert q["choices"] == ["red", "blue"] and q["id"].startswith("asker-")
    # the question is a plain fact on the blackboard
    fact = person.bb.get(f"tca.ask.{q['id']}")
    assert fact.value["state"] == "open" and fact.writer == "asker"
    with pytest.raises(Refused, match="one of"):
        answer(person, q["id"], "green")
    answer(person, q["id"], "blue", by="tester")
    t.join(10)
    assert t.error is None and t.result == "blue"
    assert person.bb.get(f"tca.answer.{q['id']}").value["text"] == "blue"
    done = questions(person)[0]
    assert (done["state"], done["answer"], done["by"]) == ("answered", "blue", "tester")
    assert open_questions(person) == []
    with pytest.raises(Refused, match="answered"):
        answer(person, q["id"], "red")
    with pytest.raises(NotFound):
        answer(person, "nobody-00000000", "x")


def test_unanswered_question_times_out_and_expires(central, module_factory):
    from tca.errors import Timeout
    from tca.tools.view.ask import ask, open_questions, questions

    asker = module_factory("asker").connect()
    t0 = time.monotonic()
    with pytest.raises(Timeout):
        ask(asker, "Anyone there?", timeout=0.5)
    assert time.monotonic() - t0 < 3
    assert open_questions(asker) == []
    assert questions(asker)[0]["state"] == "expired"


def _parser():
    from tca.tools import cli, cli_view

    parser = argparse.ArgumentParser(prog="tca")
    sub = parser.add_subparsers(dest="command")
    cli_view.add_parsers(sub, cli._common)
    return parser


def test_cli_ask_and_answer(central, module_factory, capsys):
    from tca.blackboard.errors import NotFound

    parser = _parser()
    for cmd in (["view"], ["ask"], ["answer"]):
        with pytest.raises(SystemExit) as e:
            parser.parse_args([*cmd, "--help"])
        assert e.value.code == 0
    capsys.readouterr()
    args = parser.parse_args(["view", "--connect", central.address])
    assert (args.port, args.host) == (8765, "127.0.0.1")

    def run(*argv):
        a = parser.parse_args([*argv, "--connect", central.address])
        rc = a.fn(a)
        return rc, capsys.readouterr().out

    assert run("ask") == (0, "no open questions\n")
    asker = module_factory("asker").connect()
    t = Answerer(asker, "Is the lab door open?", timeout=20)
    t.start()
    procs.wait_for(lambda: json.loads(run("ask", "--json")[1]), 10, "tca ask to list the question")
    rc, out = run("ask")
    assert rc == 0 and "asker asks" in out and "Is the lab door open?" in out
    qid = json.loads(run("ask", "--json")[1])[0]["id"]
    assert out.startswith(qid)
    rc, out = run("answer", qid, "yes, wide open")
    assert rc == 0 and "answered 'yes, wide open'" in out
    t.join(10)
    assert t.result == "yes, wide open"
    assert run("ask") == (0, "no open questions\n")
    assert "answered" in run("ask", "--all")[1]
    with pytest.raises(NotFound):  # tca's main() turns it into exit 4
        run("answer", "nobody-00000000", "x")


# -- the HTTP API --------------------------------------------------------------------------------
@pytest.fixture
def viewer(central):
    from tca.tools.view.server import View, ViewServer

    srv = ViewServer(View(central.address).connect(), "127.0.0.1", 0).start()
    yield srv
    srv.close()


def http(url, body=None, headers=None, method=None):
    data = None if body is None else json.dumps(body).encode()
    h = {"Content-Type": "application/json"} if body is not None else {}
    h.update(headers or {})
    req = urllib.request.Request(url, data=data, headers=h, method=method)
    try:
        with urllib.request.urlopen(req, timeout=15) as r:
            raw = r.read()
            return r.status, (json.loads(raw) if r.headers.get("Content-Type") == "application/json" else raw)
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"{}")


def test_http_api(central, module_factory, viewer):
    make_robot(module_factory, move_time=0.05)
    user = module_factory("user").connect()
    user.bb.set("rover.speed", 0.3)
    user.bb.constrain("rover.speed <= 0.5", id="speed_limit")
    base = viewer.url
    status, page = http(base)
    assert status == 200 and b"<title>tca view</title>" in page and b"https://" not in page
    for f in ("app.js", "style.css"):
        status, body = http(base + f)
        body = body.replace(b"http://www.w3.org/2000/svg", b"")  # the SVG namespace is a name, not a fetch
        assert status == 200 and b"http://" not in body and b"https://" not in body  # all vendored
    st = http(base + "api/state")[1]
    assert st["ok"] and not st["errors"]
    names = [m["name"] for m in st["snapshot"]["modules"]]
    assert "robot" in names and viewer.view.name not in names
    assert st["facts"]["facts"][0]["key"] == "rover.speed"
    # a conflicting constraint is refused with the conflict in plain words
    status, doc = http(base + "api/constrain", {"expr": "rover.speed >= 0.8", "id": "fast"})
    assert status == 409 and doc["kind"] == "inconsistent"
    text = " ".join(doc["explanation"])
    assert "adding the constraint rover.speed >= 0.8" in text and "the fact rover.speed = 0.3" in text
    assert {c.get("id") or c.get("key") for c in doc["conflict"]} == {"fast", "rover.speed"}
    status, doc = http(base + "api/set", {"key": "rover.speed", "value": "0.9"})
    assert status == 409 and doc["kind"] == "inconsistent"
    text = " ".join(doc["explanation"])
    assert "setting rover.speed to 0.9" in text and "speed_limit: rover.speed <= 0.5" in text
    assert "retract speed_limit" in text
    assert http(base + "api/set", {"key": "rover.speed", "value": "0.4"})[1]["value"] == 0.4
    status, doc = http(base + "api/constrain", {"expr": "rover.speed <=", "id": "bad"})
    assert status == 400 and doc["kind"] == "parse_error"
    assert http(base + "api/constrain", {"expr": "rover.speed >= 0.6", "soft": "2"})[0] == 200
    v = http(base + "api/solve")[1]["violations"]
    assert v and v[0]["expr"] == "rover.speed >= 0.6"
    # goals and tree control
    status, doc = http(base + "api/goal", {"name": "mission", "data": "not json"})
    assert status == 400 and "JSON" in doc["message"]
    status, doc = http(base + "api/goal", {"name": "range", "data": '{"x": 1, "y": 2}'})
    assert status == 409 and "query" in doc["message"]
    status, doc = http(base + "api/goal", {"name": "mission", "data": '"B"', "label": "web1"})
    assert status == 200 and doc["node"] > 0
    assert user.wait("web1", timeout=20)["state"] == "achieved"
    status, doc = http(base + "api/node", {"op": "kill", "node": "nonesuch"})
    assert status >= 400
    assert http(base + "api/explain?node=web1")[1]["node"]["label"] == "web1"
    hist = http(base + "api/history?key=rover.speed")[1]
    assert [f["value"] for f in hist] == [0.3, 0.4]
    log = http(base + "api/state")[1]["log"]
    assert log["available"] and any(r["name"] == "mission" for r in log["records"])
    # requests from elsewhere are refused
    assert http(base + "api/state", headers={"Host": "evil.example:80"})[0] == 403
    assert http(base + "api/retract", {"id": "speed_limit"}, headers={"Origin": "http://evil.example"})[0] == 403
    req = urllib.request.Request(base + "api/retract", data=b'{"id": "speed_limit"}', method="POST",
                                 headers={"Content-Type": "text/plain"})
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(req, timeout=5)
    assert e.value.code == 415
    assert [c["id"] for c in user.bb.constraints()][0] == "speed_limit"


# -- the page in a real browser -----------------------------------------------------------------------
def _browser_missing() -> str | None:
    from tca.tools.view.screenshot import missing

    return missing()


def test_page_in_headless_chromium(central, module_factory, viewer, tmp_path):
    # make test installs the browser (tools/setup.sh); a missing one is a failure, not a skip
    missing = _browser_missing()
    assert missing is None, f"no browser: {missing}"
    from selenium.common.exceptions import StaleElementReferenceException, WebDriverException
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select, WebDriverWait

    from tca.tools.view.screenshot import browser, capture, screenshot

    make_robot(module_factory, move_time=3.0)  # g1 (4 moves, after m0's) outlives the test's clicks
    user = module_factory("user").connect()
    asker = module_factory("asker").connect()
    user.bb.set("rover.speed", 0.3)
    user.bb.set("rover.speed", 0.35)
    user.bb.constrain("rover.speed <= 0.5", id="speed_limit")
    user.bb.constrain("rover.speed + arm.reach <= 1", id="power_budget")
    user.bb.constrain("rover.speed >= 0.45", soft=1.0, id="go_faster")
    for y in range(4):
        user.query("range", {"x": 3.0, "y": float(y)})
    user.expand_goal("mission", "M", label="m0")  # a module's goal: appears on the page

    with browser(1400, 1000) as d:
        wait = WebDriverWait(d, 15, poll_frequency=0.05,
                             ignored_exceptions=(StaleElementReferenceException,))

        def find(css):
            return d.find_element(By.CSS_SELECTOR, css)

        def text_of(css):
            try:
                return find(css).text
            except WebDriverException:
                return ""

        def wait_text(css, *parts):
            wait.until(lambda _: all(p in text_of(css) for p in parts), f"{css} to show {parts}")
            return text_of(css)

        def click(css):
            wait.until(lambda _: find(css).is_enabled(), f"{css} to be clickable")
            for _ in range(20):
                try:
                    find(css).click()
                    return
                except StaleElementReferenceException:  # redrawn by a poll between find and click
                    time.sleep(0.05)
            raise AssertionError(f"could not click {css}")

        def state_of(label):
            try:
                return find(f'tr[data-label="{label}"]').get_attribute("data-state")
            except WebDriverException:
                return None

        d.get(viewer.url)
        wait.until(lambda _: find("body").get_attribute("data-ready") == "1", "the first poll")
        assert "live" in text_of("#status")
        # the module's goal appears, with its commands and their timelines
        wait.until(lambda _: state_of("m0") is not None, "goal m0 on the page")
        wait_text('tr[data-label="m0"]', "mission", "goal → robot")
        wait.until(lambda _: d.find_elements(By.CSS_SELECTOR, '.tree[data-root] svg rect[data-iv="achievement"]'))
        wait_text("#modules", "robot", "resource robot")
        # the person adds a goal from the page ...
        wait.until(lambda _: "mission" in [o.get_attribute("value") for o in
                                           Select(find("#goal-name")).options], "mission in the goal menu")
        Select(find("#goal-name")).select_by_value("mission")
        find("#goal-data").send_keys('"G"')
        find("#goal-label").send_keys("g1")
        click("#goal-add")
        wait_text("#goal-result", "added goal mission")
        wait.until(lambda _: state_of("g1") is not None, "goal g1 on the page")
        # ... suspends it, and sees the state change
        click('tr[data-label="g1"] button[data-op="suspend"]')
        wait.until(lambda _: state_of("g1") == "suspended", "g1 shown suspended")
        assert find('tr[data-label="g1"] .state').text == "suspended"
        assert user.tree("g1")[0]["state"] == "suspended"
        click('tr[data-label="g1"] .node-label')
        wait_text("#explain", "g1", "suspended")
        click('tr[data-label="g1"] button[data-op="resume"]')
        wait.until(lambda _: state_of("g1") not in (None, "suspended"), "g1 resumed")

        # a conflicting constraint is rejected, and the page says why in plain words
        find("#constraint-expr").send_keys("arm.reach >= 0.8")
        find("#constraint-id").send_keys("long_arm")
        click("#constraint-add")
        why = wait_text("#constraint-result", "Refused", "arm.reach >= 0.8", "the fact rover.speed = 0.35",
                        "power_budget: rover.speed + arm.reach <= 1")
        assert "bad" in find("#constraint-result").get_attribute("class")
        assert "retract power_budget" in why and "change rover.speed" in why
        assert "long_arm" not in [c["id"] for c in user.bb.constraints()]
        # a constraint that fits is added, shown, and retracted from the page
        find("#constraint-expr").clear()
        find("#constraint-expr").send_keys("rover.speed >= 0.1")
        find("#constraint-id").clear()
        find("#constraint-id").send_keys("floor")
        click("#constraint-add")
        wait_text("#constraints", "floor", "rover.speed >= 0.1")
        click('button[data-retract="floor"]')
        wait.until(lambda _: "floor" not in text_of("#constraints"), "floor retracted")
        click("#solve")
        wait_text("#solve-result", "go_faster", "rover.speed >= 0.45")

        # a module asks a person; the person answers from the page; ask() returns the answer
        q = Answerer(asker, "Which cup should I fetch?", timeout=30)
        q.start()
        wait_text("#questions", "asker asks", "Which cup should I fetch?")
        find("input.answer-text").send_keys("the red one")
        click("#questions button[data-answer]")
        q.join(10)
        assert q.error is None and q.result == "the red one"
        wait_text("#questions", "“the red one”")
        q2 = Answerer(asker, "Is the lab door open?", choices=["open", "closed"], timeout=30)
        q2.start()
        wait.until(lambda _: d.find_elements(By.CSS_SELECTOR, '#questions button[data-choice="closed"]'))
        click('#questions button[data-choice="closed"]')
        q2.join(10)
        assert q2.result == "closed"

        # blackboard history plot and the message log timeline
        wait.until(lambda _: d.find_elements(By.CSS_SELECTOR, "#history-plot circle"), "the history plot")
        assert len(d.find_elements(By.CSS_SELECTOR, "#history-plot circle")) == 2
        wait.until(lambda _: d.find_elements(By.CSS_SELECTOR, "#log-plot rect"), "the log timeline")
        wait_text("#log", "mission", "range", "move")
        Select(find("#log-class")).select_by_value("query")
        wait.until(lambda _: "mission" not in text_of("#log") and "range" in text_of("#log"), "log filtered")
        Select(find("#log-class")).select_by_value("")

        # a picture of the page, for people
        click('tr[data-label="g1"] .node-label')
        time.sleep(1.2)
        shot = capture(d, tmp_path / "view.png")
        click('tr[data-label="g1"] button[data-op="kill"]')
        wait.until(lambda _: state_of("g1") == "killed", "g1 killed")
        assert user.tree("g1")[0]["state"] == "killed"

    png = shot.read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    other = screenshot(viewer.url, tmp_path / "view-standalone.png")
    assert other.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# -- served beyond loopback: a token; clients that go away ------------------------------------------
def test_token_needed_beyond_loopback(central, tmp_path):
    import re
    import socket

    port = procs.free_port()
    log = tmp_path / "view.log"
    p = procs.start_python(["-m", "tca.tools.cli", "view", "--host", "0.0.0.0", "--port", str(port)],
                           address=central.address, log=log)
    try:
        procs.wait_for(lambda: "?token=" in log.read_text(), 30, "tca view to print its URL with the token")
        text = log.read_text()
        assert "beyond this machine" in text and "needs the token" in text  # the warning on stderr
        token = re.search(r"\?token=([A-Za-z0-9_\-%]+)", text).group(1)
        base = f"http://127.0.0.1:{port}/"
        assert http(base + "api/state")[0] == 401
        status, doc = http(base + "api/state?token=wrong")
        assert status == 401 and "token" in doc["message"]
        assert http(base + "api/goal", {"name": "x"})[0] == 401
        assert http(base + "api/state?token=" + token)[0] == 200
        assert http(base + "api/state", headers={"X-TCA-Token": token})[0] == 200
        with urllib.request.urlopen(base + "?token=" + token, timeout=15) as r:  # the page sets the cookie
            cookie = r.headers["Set-Cookie"]
        assert cookie.startswith(f"tca_view_token={token}") and "HttpOnly" in cookie
        assert http(base + "api/state", headers={"Cookie": cookie.split(";")[0]})[0] == 200
        # clients hanging up mid-response leave no traceback in the server's output
        for _ in range(20):
            s = socket.create_connection(("127.0.0.1", port), timeout=5)
            s.sendall(f"GET /app.js?token={token} HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n".encode())
            s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
            s.close()  # RST: the server's write fails
        assert http(base + "api/state?token=" + token)[0] == 200
        time.sleep(0.3)
        out = log.read_text()
        assert "Traceback" not in out and "BrokenPipe" not in out and "ConnectionReset" not in out, out
    finally:
        procs.stop(p)


def test_loopback_needs_no_token(viewer):
    assert viewer.token is None and "token" not in viewer.url
    assert http(viewer.url + "api/state")[0] == 200


def test_trees_collapse_and_readable_snapshot(central, module_factory, tmp_path):
    missing = _browser_missing()
    assert missing is None, f"no browser: {missing}"
    from PIL import Image
    from selenium.common.exceptions import StaleElementReferenceException, WebDriverException
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import WebDriverWait

    from tca.tools.view.report import snapshot_view
    from tca.tools.view.screenshot import browser
    from tca.tools.view.server import View, ViewServer

    make_robot(module_factory, move_time=0.02)
    user = module_factory("user").connect()
    user.expand_goal("mission", "A", label="done1")
    assert user.wait("done1", timeout=20)["state"] == "achieved"
    slow = module_factory("slowbot")

    @slow.handler("crawl", cls="command", format="string")
    def crawl(where, ctx):
        ctx.killed.wait(30)

    @slow.handler("trip", cls="goal", format="string")
    def trip(where):
        slow.execute_command("crawl", where + "1")
        slow.execute_command("crawl", where + "2")

    slow.connect()
    user.expand_goal("trip", "B", label="live1")
    procs.wait_for(lambda: len(user.tree("live1")[0].get("children") or []) >= 1, 20, "live1's commands")

    srv = ViewServer(View(central.address).connect(), "127.0.0.1", 0).start()
    try:
        with browser(1400, 900) as d:
            wait = WebDriverWait(d, 15, poll_frequency=0.05, ignored_exceptions=(StaleElementReferenceException,))

            def rows():
                try:
                    return [(e.get_attribute("data-label"), e.get_attribute("data-collapsed"))
                            for e in d.find_elements(By.CSS_SELECTOR, "#trees tr[data-node]")]
                except WebDriverException:
                    return []

            d.get(srv.url)
            wait.until(lambda _: any(label == "live1" for label, _c in rows()), "the trees on the page")
            got = dict(rows())
            assert got["done1"] == "1" and got["live1"] == "0"        # ended collapsed, live expanded
            n_live = len(rows())
            assert not any(label.startswith("A") for label, _c in rows() if label)  # done1's moves hidden
            d.find_element(By.CSS_SELECTOR, 'tr[data-label="done1"] button[data-toggle]').click()
            wait.until(lambda _: dict(rows()).get("done1") == "0", "done1 expanded")
            time.sleep(2.5)                                           # two polls: the choice holds
            assert dict(rows())["done1"] == "0" and len(rows()) > n_live
            b = d.find_element(By.CSS_SELECTOR, 'tr[data-label="live1"] button[data-toggle]')
            assert b.get_attribute("aria-expanded") == "true"
            b.send_keys(Keys.ENTER)                                   # the toggle works from the keyboard
            wait.until(lambda _: dict(rows()).get("live1") == "1", "live1 collapsed by keyboard")
            focused = d.switch_to.active_element.get_attribute("data-toggle")
            assert focused == d.find_element(By.CSS_SELECTOR, 'tr[data-label="live1"]').get_attribute("data-node")
    finally:
        srv.close()

    png = snapshot_view(central.address, tmp_path / "view.png")
    assert png == tmp_path / "view.png"
    assert Image.open(png).size == (1400, 900)
    full = Image.open(tmp_path / "view-full.png")
    assert full.size[0] == 1400 and full.size[1] >= 900
