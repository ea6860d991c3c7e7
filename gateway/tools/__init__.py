"""Helpers of the offline commands: packet-capture files, cyclictest, progress bars."""
