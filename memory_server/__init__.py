"""skillmemo.memory_server"""
