"""Learner plugins: dpg, cal, mpml on one DPG core."""
