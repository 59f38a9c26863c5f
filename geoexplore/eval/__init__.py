"""geoexplore.eval"""
