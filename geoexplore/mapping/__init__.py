"""geoexplore.mapping"""
