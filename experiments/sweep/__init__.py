"""Run a grid of agent types x maps x seeds (thesis chapter 6), resumably, then evaluate
every stored policy, keep the best per agent type and map, and write the report.

    python -m experiments.sweep --preset quick
    python -m experiments.sweep --preset thesis-g --dry-run

All seeds of one (agent type, map) train in one vmapped process; re-running the same
command skips finished runs and resumes unfinished ones from their last finished call.

Modules: ``presets`` (schema, grid expansion, jobs), ``folder`` (the results layout: the only
code that knows file names), ``files`` (their formats), ``runner`` (one run), ``executors``
(local pool, Ray; ``cores``: the cores it may use), ``budget`` (memory check, cost estimate),
``progress``, ``cli`` (the command).
"""
