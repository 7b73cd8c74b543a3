"""Trial logs: the MCAP writer (in the record format of protocols/record.py) and the salvage of a killed one."""
