"""``tests/tools/`` holds harnesses run as scripts (``fuzz_campaign.py``), not test modules: none
of its files is collected, not even for the ``--doctest-modules`` run of the default suite
(importing the harness sets environment variables and ``sys.path`` for the whole process)."""

collect_ignore_glob = ["*.py"]
