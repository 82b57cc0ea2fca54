"""``quatd view --config F [--listen 127.0.0.1:8088]``: the live view's web server.

aiohttp, because one well-kept package gives the HTTP server and WebSockets together (no
ASGI server beside it) and runs in this process's own event loop.  It serves one page
(``quatd/view/static/``: plain HTML, JavaScript and canvas, nothing fetched from the network)
and pushes ``Feed.update`` to each open page ~30 times a second over ``/ws``; ``/api/latest``
gives the same document once (scripts, tests).  It binds 127.0.0.1 unless told otherwise and
changes nothing in the daemon: it reads the daemon's udp sinks and its control socket.

A page that stops reading does not make the server queue: each push waits for the previous
one to drain (``skipped`` counts the pushes a slow page missed), so the server holds at most
one update per page.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from importlib import resources
from typing import Any

from quatd.view.feed import Feed

log = logging.getLogger("quatd.view")

#: pushes a second to each page
PUSH_HZ = 30.0


class ViewServer:
    """The page, ``/ws`` and ``/api/latest`` over a ``Feed``."""

    def __init__(self, feed: Feed, about: dict[str, Any]) -> None:
        self.feed = feed
        #: the table as configured (conventions, units, mounts) and the sinks read
        self.about = about
        self.pages = 0
        self.skipped = 0
        self.pushed = 0

    def app(self) -> Any:
        from aiohttp import web

        app = web.Application()
        app.router.add_get("/", self._index)
        app.router.add_get("/view.js", self._script)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/api/latest", self._latest)
        return app

    async def _index(self, request: Any) -> Any:
        from aiohttp import web

        return web.Response(text=_static("index.html"), content_type="text/html")

    async def _script(self, request: Any) -> Any:
        from aiohttp import web

        return web.Response(text=_static("view.js"), content_type="application/javascript")

    def document(self, after: dict[str, int]) -> dict[str, Any]:
        doc = self.feed.update(after)
        doc["about"] = self.about
        doc["server"] = {"pages": self.pages, "skipped": self.skipped, "pushed": self.pushed}
        return doc

    async def _latest(self, request: Any) -> Any:
        from aiohttp import web

        return web.json_response(self.document({name: 1 << 62 for name in
                                                self.feed.traces} | {"flags": 1 << 62}))

    async def _ws(self, request: Any) -> Any:
        from aiohttp import WSMsgType, web

        ws = web.WebSocketResponse(heartbeat=10.0)
        await ws.prepare(request)
        self.pages += 1
        after: dict[str, int] = {}
        pending: asyncio.Task | None = None
        try:
            while not ws.closed:
                if pending is not None and not pending.done():
                    self.skipped += 1  # the page has not taken the last one yet
                else:
                    doc = self.document(after)
                    for name, tr in doc["traces"].items():
                        if tr["seq"]:
                            after[name] = tr["seq"][-1]
                    if doc["flags"]["seq"]:
                        after["flags"] = doc["flags"]["seq"][-1]
                    pending = asyncio.ensure_future(ws.send_str(json.dumps(doc)))
                    self.pushed += 1
                try:
                    msg = await ws.receive(timeout=1.0 / PUSH_HZ)
                except TimeoutError:
                    continue
                if msg.type in (WSMsgType.CLOSE, WSMsgType.CLOSED, WSMsgType.ERROR):
                    break
        finally:
            self.pages -= 1
            if pending is not None:
                pending.cancel()
        return ws


def _static(name: str) -> str:
    return (resources.files("quatd.view") / "static" / name).read_text(encoding="utf-8")


def serve(config: str, listen: str = "127.0.0.1:8088", seconds: float | None = None) -> int:
    """Run the view for the daemon of ``config``; the exit code (2: the configuration,
    1: the daemon or the port)."""
    from quatd.service.control import default_socket_path, query
    from quatd.stream.config import load_config_or_log
    from quatd.wire.netaddr import parse_address

    loaded = load_config_or_log(config, log)
    if loaded is None:
        return 2
    cfg, options = loaded
    sinks = [{"address": options[("sink", i)].address,
              "publish": options[("sink", i)].publish}
             for i, s in enumerate(cfg.sink) if s.driver == "udp"]
    if not sinks:
        log.error("%s has no udp sink: the view reads the daemon's published blocks (add a "
                  "[[sink]] driver = \"udp\", e.g. address = \"239.1.2.3:9100\", which any "
                  "number of readers can share)", config)
        return 2
    ctl = cfg.daemon.control_socket or default_socket_path(cfg.table.id)
    try:
        query(ctl, timeout=2.0)
    except (OSError, ValueError) as exc:
        log.error("quatd is not running for table %r (its control socket %s: %s): start "
                  "it first (quatd run --config %s)", cfg.table.id, ctl,
                  getattr(exc, "strerror", None) or exc, config)
        return 1
    host, _, port = listen.rpartition(":")
    try:
        port_no = int(port)
        parse_address(listen)
    except ValueError:
        log.error("--listen %s: expected HOST:PORT", listen)
        return 2
    try:
        feed = Feed(sinks, cfg.table.sample_rate_hz, cfg.table.sensors, ctl)
    except OSError as exc:
        log.error("cannot read the daemon's udp sink(s) %s: %s (a unicast address is "
                  "taken by its one reader, the control loop: give the daemon a second udp "
                  "sink, multicast, for the view)", ", ".join(s["address"] for s in sinks),
                  exc.strerror or exc)
        return 1
    t = cfg.table
    about = {"table": t.id, "sensors": t.sensors, "rate_hz": t.sample_rate_hz,
             "order": t.order, "units": t.units, "angle_units": "rad (as published)",
             "gravity": t.gravity,
             "mount": [m.model_dump(exclude_none=True) for m in t.mount],
             "sinks": sinks, "decimation": feed.every}
    server = ViewServer(feed.start(), about)
    try:
        return asyncio.run(_run(server, host or "127.0.0.1", port_no, seconds))
    except OSError as exc:
        log.error("--listen %s: %s", listen, exc.strerror or exc)
        return 1
    finally:
        feed.close()


async def _run(server: ViewServer, host: str, port: int, seconds: float | None) -> int:
    import signal

    from aiohttp import web

    runner = web.AppRunner(server.app(), access_log=None)
    await runner.setup()
    site = web.TCPSite(runner, host, port, reuse_address=False)
    try:
        await site.start()
    except OSError:
        await runner.cleanup()
        raise
    bound = site._server.sockets[0].getsockname()  # the port, when 0 was asked
    log.info("view on http://%s:%d/", bound[0], bound[1])
    print(f"view on http://{bound[0]}:{bound[1]}/", flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(stop.wait(), timeout=seconds)
    await runner.cleanup()
    return 0
