<?xml version="1.0" encoding="UTF-8"?>
<!-- Three lanes (index 0 = rightmost), speed limit 30 m/s. -->
<edges>
    <edge id="highway" from="start" to="end" numLanes="3" speed="30.0" priority="1"/>
</edges>
