# The tests import the package `loca` from the build tree (PYTHONPATH, set by ctest) and the
# example agents from the folder above.
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
