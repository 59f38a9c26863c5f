"""geoexplore.slam"""
