"""skillmemo.policy_client"""
