"""The steve-audio command line: every argparse definition, one module per command group."""
