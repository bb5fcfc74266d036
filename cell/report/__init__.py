"""The report wing: what the trace tells people. ``production`` (counts, yield, OEE and the detail of a
selection), ``reader`` (the read-only connection it reads through: the bare DB-API driver, no SQLAlchemy),
``html_page`` (the self-contained HTML report), ``csv_export`` (the CSV files of a selection) and ``qualify_page``
(the HTML page of a recipe qualification)."""
