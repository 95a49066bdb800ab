"""The ``viola-rl`` subcommands that wire the library's layers together (agents, evaluation, data).

Each module parses one command's arguments and calls library functions that do the work; it is the only place
where a saved agent is loaded for evaluation, so ``viola_rl.evaluation`` never imports ``viola_rl.agents``
(the layering test, ``tests/test_layering.py``, holds every package to its direction).
"""
