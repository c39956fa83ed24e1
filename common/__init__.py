"""Code more than one service needs; the services import this package, never each other."""
