<?xml version="1.0" encoding="UTF-8"?>
<!-- A straight highway, 5 km long. Node ids are used by highway.edg.xml. -->
<nodes>
    <node id="start" x="0.0" y="0.0" type="priority"/>
    <node id="end" x="5000.0" y="0.0" type="priority"/>
</nodes>
