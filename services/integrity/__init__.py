"""The integrity monitor: risk, protection levels, availability, alarms (§VI, §VII-C)."""
