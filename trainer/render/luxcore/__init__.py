"""LuxCore side of the trainer: scene package -> LuxCore scene (``scene``), equal-time BDPT and
Metropolis BDPT renders in a child process (``render``); see docs/luxcore.md.  Never imports
``pyluxcore`` in the trainer's own process."""
