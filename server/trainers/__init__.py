"""Trainers: plugins that turn an export into a trained model (docs/training.md).

A trainer is a `Trainer` (server.trainers.plugin) found through the entry-point group
`vitamin.trainers`; runs live under `<data root>/runs/<id>/` (server.trainers.runs).
"""
