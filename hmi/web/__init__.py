"""Browser dashboard for the RT daemon (`itbot hmi web`, docs/WEB.md): an aiohttp server in the HMI
process (`hmi.web.server`) and a static page (`static/`, uPlot vendored). Talks to the daemon only
through `hmi.client` and `hmi.telemetry`; never imports numba."""
