"""Replay of recorded sessions through the live pipeline (issue 8).

A session's device samples come back through device backends that read it
(``backend.replay.devices``), so the estimators, the controller, the views and the API run
unchanged; ``backend.replay.player`` paces them (play, pause, seek, rate, loop) and puts the
controller through the session's recorded commands; ``backend.replay.rerun`` does the same
headless and as fast as possible, writing a new session (software in the loop).
"""
