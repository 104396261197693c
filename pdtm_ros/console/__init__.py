"""The operator console in a browser (`pdtm console RUN`, `pdtm rig --console`): :mod:`.server` (aiohttp, the
page, the HTTP API, the token and origin checks), :mod:`.live` (the console's ROS node: the rig's streams
decimated), :mod:`.record` (a finished run or a bag, for the time slider); the page in ``static/`` with uPlot
vendored from npm (``static/vendor/uplot``, its MIT licence beside it)."""
