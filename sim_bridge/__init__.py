"""skillmemo.sim_bridge"""
