"""The live viewer: a local aiohttp server (HTTP + WebSocket on one port) and a three.js page.

The protocol is defined in :mod:`hybridfluid.viewer.protocol`; the server in
:mod:`hybridfluid.viewer.server` (imported lazily: aiohttp loads only when the viewer runs).
"""
