"""geoexplore.planning"""
