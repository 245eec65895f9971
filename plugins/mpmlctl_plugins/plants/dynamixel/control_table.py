"""The XM430 control table used by this plugin.

There is one table in the project, :mod:`mpmlctl.emulator.control_table`, shared with the bus
emulator so that the plant and the emulator can never disagree on an address. It lives on the core
side because the core's emulator must not import a plugin; this module re-exports it.
"""

from mpmlctl.emulator.control_table import *  # noqa: F403
