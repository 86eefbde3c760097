"""The daemon's live web page (``docs/web.md``): latest PSF, correction, Strehl and latency.

``WebView`` subscribes to the public telemetry and serves a read-only page on loopback;
the daemon starts one when ``[web] enabled = true``.
"""

from ffloop.web.server import WebView, start_for_daemon
from ffloop.web.state import LiveState

__all__ = ["LiveState", "WebView", "start_for_daemon"]
