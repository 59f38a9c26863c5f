"""geoexplore.cli"""
