"""firmware_host/emulator"""
