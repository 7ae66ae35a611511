"""The review page of ``gnmap view``: a local web server for one release's layers (``server``) and
headless Chromium for its screenshots and browser tests (``browser``). The page itself is ``web/``."""
