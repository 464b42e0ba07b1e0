"""The plant's record database on PostgreSQL (``database = "postgresql://..."``): the results index of every line
and the consoles' audit trails in one database, through psycopg 3.

* ``link``: one connection, made again after it broke, and the driver's errors said in linecal's terms.
* ``schema``: the versioned migrations (``migrations/NNNN_name.sql``), run by a writer when it connects.
* ``index`` and ``audit``: the rows, each line's a chain of its own.
"""
