"""The test bench: plant emulator, runtime and reference player on one bus.

Nothing imports ``hil``; it may use every other package.
"""
