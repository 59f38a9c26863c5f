"""geoexplore.explore"""
