"""The wire contract between stations and services: key expressions, messages and their encodings.

Everything on the bus is versioned by the ``v1`` chunk of its key and by the encoding it declares;
a receiver refuses what it does not know, logs it with its key and counts it.
"""
