"""`nmpc-lbf eval`: suites of generated and fixed scenarios run with every method side by side (DESIGN section 9).

suite.py reads a suite file into episodes, families.py generates their scenarios, pathcheck.py vets them.
"""
