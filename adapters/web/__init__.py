"""The operator's live view in a browser (``docs/view.md``): model, feeds and the HTTP server."""
