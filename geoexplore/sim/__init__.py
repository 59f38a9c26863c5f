"""geoexplore.sim"""
