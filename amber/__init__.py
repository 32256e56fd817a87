"""The ``amber`` command line: one entry point over the env, the tracker and the agents."""
