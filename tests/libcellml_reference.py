"""An independent reference: libcellml's own generated Python code for a model.

This path shares nothing with myoforge's generator beyond libcellml's parser and analyser: the
equations are printed by libcellml's Generator (Python profile) and executed as Python.  It is the
code `myoforge reference` uses (myoforge.verify.LibcellmlPython), so the tests check the same
reference path that users' CI runs.
"""
from myoforge.verify import LibcellmlPython as LibcellmlModel  # noqa: F401
