"""The live view (``quatd view``): a local web page of the daemon's published stream.

A separate process: it reads the daemon's udp sinks and control socket (``feed.py``) and
serves one page over HTTP and a WebSocket (``server.py``, aiohttp; the page in
``static/``).  Needs the ``view`` extra (``pip install 'quatd[view]'``: aiohttp).
"""
