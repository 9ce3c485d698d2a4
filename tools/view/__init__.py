"""`tca view`: the web viewer of central (modules, task trees, blackboard, message log),
and questions a module asks a person.

- :mod:`tools.view.server`: the HTTP server and its JSON endpoints (``serve``, ``ViewServer``)
- :mod:`tools.view.ask`: ``ask(module, question, choices=None, timeout=None)``,
  ``open_questions(module)``, ``answer(module, qid, text)``
- :mod:`tools.view.screenshot`: ``screenshot(url, path)`` with headless Chromium

    from tca.tools.view.server import serve
    from tca.tools.view.screenshot import screenshot
    srv = serve("tcp/127.0.0.1:7447", port=0, background=True)
    screenshot(srv.url, "view.png")
    srv.close()
"""
