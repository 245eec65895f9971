"""Learner plugins: dpg, cal and mpml on one DPG core (see docs/learners.md).

Kept free of imports so that ``mpmlctl_plugins.learners.policy`` loads with numpy alone.
"""
