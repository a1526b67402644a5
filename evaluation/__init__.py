"""`nmpc-lbf eval`: suites of generated and fixed scenarios run with every method side by side (docs/suite.md).

suite.py reads a suite file into episodes, families.py generates their scenarios, pathcheck.py vets them.
"""
