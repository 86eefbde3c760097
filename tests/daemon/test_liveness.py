"""The control node's watch on the other nodes outlives a failing check."""

from __future__ import annotations

import zmq
from polling import wait_until

from ffloop.command_server import CommandServer, Dispatcher
from ffloop.commands import COMMANDS
from ffloop.daemon.liveness import NodeWatch


def test_an_error_in_one_check_does_not_end_the_watch(tmp_path):
    ctx = zmq.Context()
    checks = []

    def on_check(node, transition, reply, client):
        checks.append(reply)
        if len(checks) == 1:
            raise RuntimeError("a bug in the callback")

    handlers = {name: (lambda args: {"running": True, "uptime_s": 1.0}) for name in COMMANDS}
    dispatcher = Dispatcher(handlers, reference_dir=tmp_path)
    with CommandServer(dispatcher, "tcp://127.0.0.1:0", ctx=ctx) as server:
        watch = NodeWatch(
            ctx,
            {"worker": server.endpoint},
            interval_s=0.02,
            lost_s=1.0,
            timeout_s=1.0,
            on_check=on_check,
        )
        watch.start()
        try:
            wait_until(lambda: len(checks) >= 3, 5.0, "checks after the failing one")
        finally:
            watch.stop()
    ctx.destroy(linger=0)
    assert all(reply["running"] for reply in checks)
