"""Replay: a log's recorded inputs through today's unchanged trial code (compare.py), and what `valve replay --out`
writes (files.py). The replay drivers are drivers/replay.py; the log reader that feeds them is runner/log/tape.py."""
