"""mflc: host side of the multi-function learning control firmware/host pair."""

__version__ = "0.1.0"
