"""The benchmarks behind `nmpc-lbf bench {world,controller,fleet}`, one module each.

controller: one agent's controller on a fixed seeded sequence of scans and poses (no world, no Zenoh);
world: World.observe() + World.step() for 1, 8 and 64 robots; fleet: agents in realtime through the
launcher. cli is the `nmpc-lbf bench` dispatcher. This package imports nothing itself, so that
benchmarks.world sets its thread-pool variables before numpy is first imported.
"""
