"""``python -m dtcbf.cli``: the ``dtcbf`` command line (:func:`dtcbf.cli.console_main`)."""

import os
import sys

from . import console_main

# Under ``python -m`` CPython ends the process by SIGINT if a KeyboardInterrupt was ever
# raised inside code that an extension module ran while importing (its "unhandled
# interrupt" flag is then never reset), even though main handled it and returned 130:
# leave with the status main returned, after flushing what was written.
_code = console_main()
for _stream in (sys.stdout, sys.stderr):
    try:
        _stream.flush()
    except (OSError, ValueError):
        pass
os._exit(_code)
