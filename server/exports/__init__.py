"""Datasets made from processed sessions (docs/exports.md).

One module per format declares itself (`FORMAT = ExportFormat(...)`, `server.exports.spec`)
and is listed once in `server.exports.registry.FORMATS`. `server.exports.run` plans an
export from the sessions' derived files, streams their frames through worker processes
and writes the dataset beside its destination, then renames it into place.
"""
