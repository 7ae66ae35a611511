-- Prefect's own database beside the map database (POSTGRES_DB=gnmap is created by the image).
CREATE DATABASE prefect OWNER gnmap;
