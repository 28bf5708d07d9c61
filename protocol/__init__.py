"""skillmemo.protocol"""
