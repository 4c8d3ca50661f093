<?xml version="1.0" encoding="UTF-8"?>
<!-- A straight one-lane road, 20 km long, for leader replay. -->
<nodes>
    <node id="start" x="0.0" y="0.0" type="priority"/>
    <node id="end" x="20000.0" y="0.0" type="priority"/>
</nodes>
