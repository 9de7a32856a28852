"""The contract both sides import: manifest models, topic names, MCAP I/O, the session clock.

It imports neither `device` nor `server`.
"""
