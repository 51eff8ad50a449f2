"""The dashboard: server-rendered pages (Jinja2) with a little JavaScript; libraries vendored in static/vendor."""
