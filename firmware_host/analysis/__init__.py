"""firmware_host/analysis"""
