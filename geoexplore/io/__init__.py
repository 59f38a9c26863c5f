"""geoexplore.io"""
