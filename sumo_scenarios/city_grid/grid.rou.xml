<?xml version="1.0" encoding="UTF-8"?>

<routes xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/routes_file.xsd">
    <vType id="car" length="5.00" minGap="2.50" speedFactor="normc(1.00,0.10,0.20,2.00)" carFollowModel="IDM" accel="2.6" decel="4.5" emergencyDecel="9" tau="1.0" delta="4"/>
    <vehicle id="0" type="car" depart="0.00">
        <route edges="B2C2 C2C1 C1B1 B1B0 B0C0"/>
    </vehicle>
    <vehicle id="1" type="car" depart="2.00">
        <route edges="C0B0 B0B1 B1B2 B2B3"/>
    </vehicle>
    <vehicle id="2" type="car" depart="4.00">
        <route edges="C3D3 D3D2 D2D1 D1C1 C1B1 B1B0"/>
    </vehicle>
    <vehicle id="3" type="car" depart="6.00">
        <route edges="B3B2 B2B1 B1C1 C1C0"/>
    </vehicle>
    <vehicle id="4" type="car" depart="8.00">
        <route edges="D2C2 C2C1 C1C0 C0B0"/>
    </vehicle>
    <vehicle id="5" type="car" depart="10.00">
        <route edges="D0C0 C0C1 C1D1 D1D2 D2C2"/>
    </vehicle>
    <vehicle id="6" type="car" depart="12.00">
        <route edges="B1B0 B0C0 C0C1 C1C2 C2C3 C3B3"/>
    </vehicle>
    <vehicle id="7" type="car" depart="14.00">
        <route edges="B3B2 B2A2 A2A1 A1B1"/>
    </vehicle>
    <vehicle id="8" type="car" depart="16.00">
        <route edges="B3B2 B2B1 B1C1 C1D1 D1D0"/>
    </vehicle>
    <vehicle id="9" type="car" depart="18.00">
        <route edges="C0D0 D0D1 D1C1 C1C0 C0B0 B0A0 A0A1"/>
    </vehicle>
    <vehicle id="10" type="car" depart="20.00">
        <route edges="A0A1 A1A2 A2A3 A3B3 B3C3"/>
    </vehicle>
    <vehicle id="11" type="car" depart="22.00">
        <route edges="D1D0 D0C0 C0B0 B0B1"/>
    </vehicle>
    <vehicle id="12" type="car" depart="24.00">
        <route edges="B1B2 B2C2 C2D2 D2D1 D1D0"/>
    </vehicle>
    <vehicle id="13" type="car" depart="26.00">
        <route edges="A3B3 B3C3 C3C2 C2C1 C1B1"/>
    </vehicle>
    <vehicle id="14" type="car" depart="28.00">
        <route edges="B0B1 B1C1 C1D1 D1D2 D2D3 D3C3"/>
    </vehicle>
    <vehicle id="15" type="car" depart="30.00">
        <route edges="D0C0 C0C1 C1C2 C2C3 C3B3 B3A3"/>
    </vehicle>
    <vehicle id="16" type="car" depart="32.00">
        <route edges="A2A1 A1A0 A0B0 B0C0 C0D0"/>
    </vehicle>
    <vehicle id="17" type="car" depart="34.00">
        <route edges="C2C3 C3D3 D3D2 D2C2 C2C1 C1C0 C0D0"/>
    </vehicle>
    <vehicle id="18" type="car" depart="36.00">
        <route edges="D3C3 C3C2 C2C1 C1C0"/>
    </vehicle>
    <vehicle id="19" type="car" depart="38.00">
        <route edges="C1C0 C0B0 B0B1 B1B2 B2B3 B3A3"/>
    </vehicle>
    <vehicle id="20" type="car" depart="40.00">
        <route edges="C1B1 B1A1"/>
    </vehicle>
    <vehicle id="21" type="car" depart="42.00">
        <route edges="B3B2 B2A2 A2A1 A1B1"/>
    </vehicle>
    <vehicle id="22" type="car" depart="44.00">
        <route edges="C2C3 C3B3 B3B2 B2B1 B1A1"/>
    </vehicle>
    <vehicle id="23" type="car" depart="46.00">
        <route edges="D2D3 D3C3 C3C2 C2C1 C1B1"/>
    </vehicle>
    <vehicle id="24" type="car" depart="48.00">
        <route edges="D3D2 D2D1"/>
    </vehicle>
    <vehicle id="25" type="car" depart="50.00">
        <route edges="D0C0 C0B0 B0A0 A0A1 A1A2"/>
    </vehicle>
    <vehicle id="26" type="car" depart="52.00">
        <route edges="C1C2 C2B2 B2B3 B3C3"/>
    </vehicle>
    <vehicle id="27" type="car" depart="54.00">
        <route edges="B0B1 B1B2 B2C2 C2C3 C3B3"/>
    </vehicle>
    <vehicle id="28" type="car" depart="56.00">
        <route edges="A2A1 A1B1 B1B0 B0A0"/>
    </vehicle>
    <vehicle id="29" type="car" depart="58.00">
        <route edges="D0C0 C0B0 B0B1 B1B2"/>
    </vehicle>
    <vehicle id="30" type="car" depart="60.00">
        <route edges="D0D1 D1C1 C1C0 C0B0 B0A0 A0A1 A1B1"/>
    </vehicle>
    <vehicle id="31" type="car" depart="62.00">
        <route edges="A2B2 B2C2 C2C3"/>
    </vehicle>
    <vehicle id="32" type="car" depart="64.00">
        <route edges="C2C1 C1B1 B1A1 A1A0 A0B0"/>
    </vehicle>
    <vehicle id="33" type="car" depart="66.00">
        <route edges="B2A2 A2A3 A3B3 B3C3 C3D3 D3D2"/>
    </vehicle>
    <vehicle id="34" type="car" depart="68.00">
        <route edges="D3C3 C3B3 B3A3 A3A2"/>
    </vehicle>
    <vehicle id="35" type="car" depart="70.00">
        <route edges="A2A1 A1B1 B1B0 B0A0"/>
    </vehicle>
    <vehicle id="36" type="car" depart="72.00">
        <route edges="A0B0 B0B1 B1B2 B2C2"/>
    </vehicle>
    <vehicle id="37" type="car" depart="74.00">
        <route edges="A1B1 B1B0 B0C0"/>
    </vehicle>
    <vehicle id="38" type="car" depart="76.00">
        <route edges="B0A0 A0A1 A1B1 B1C1 C1C2 C2B2"/>
    </vehicle>
    <vehicle id="39" type="car" depart="78.00">
        <route edges="A1B1 B1B2 B2B3 B3C3 C3D3 D3D2"/>
    </vehicle>
    <vehicle id="40" type="car" depart="80.00">
        <route edges="C3B3 B3B2 B2C2 C2D2 D2D1 D1C1"/>
    </vehicle>
    <vehicle id="41" type="car" depart="82.00">
        <route edges="D2D1 D1C1 C1C2 C2C3 C3B3 B3A3 A3A2"/>
    </vehicle>
    <vehicle id="42" type="car" depart="84.00">
        <route edges="A1A0 A0B0 B0B1 B1B2 B2C2 C2C1"/>
    </vehicle>
    <vehicle id="43" type="car" depart="86.00">
        <route edges="C0D0 D0D1 D1C1 C1C0 C0B0 B0A0 A0A1"/>
    </vehicle>
    <vehicle id="44" type="car" depart="88.00">
        <route edges="C3B3 B3B2 B2B1 B1C1"/>
    </vehicle>
    <vehicle id="45" type="car" depart="90.00">
        <route edges="B0B1 B1C1 C1D1 D1D2 D2D3"/>
    </vehicle>
    <vehicle id="46" type="car" depart="92.00">
        <route edges="B2A2 A2A3 A3B3 B3C3 C3C2 C2D2 D2D3"/>
    </vehicle>
    <vehicle id="47" type="car" depart="94.00">
        <route edges="A0A1 A1A2 A2A3 A3B3"/>
    </vehicle>
    <vehicle id="48" type="car" depart="96.00">
        <route edges="D1D2 D2C2 C2C1 C1B1"/>
    </vehicle>
    <vehicle id="49" type="car" depart="98.00">
        <route edges="C2B2 B2A2 A2A1 A1A0"/>
    </vehicle>
    <vehicle id="50" type="car" depart="100.00">
        <route edges="B3A3 A3A2 A2A1 A1A0 A0B0 B0C0"/>
    </vehicle>
    <vehicle id="51" type="car" depart="102.00">
        <route edges="A2B2 B2B1 B1B0 B0C0 C0C1"/>
    </vehicle>
    <vehicle id="52" type="car" depart="104.00">
        <route edges="B3C3 C3C2 C2C1 C1C0 C0D0"/>
    </vehicle>
    <vehicle id="53" type="car" depart="106.00">
        <route edges="B3C3 C3C2 C2B2 B2B1 B1B0"/>
    </vehicle>
    <vehicle id="54" type="car" depart="108.00">
        <route edges="B3B2 B2B1 B1C1 C1D1 D1D0 D0C0"/>
    </vehicle>
    <vehicle id="55" type="car" depart="110.00">
        <route edges="A3B3 B3C3 C3D3 D3D2"/>
    </vehicle>
    <vehicle id="56" type="car" depart="112.00">
        <route edges="C2D2 D2D1 D1D0 D0C0 C0B0 B0A0 A0A1"/>
    </vehicle>
    <vehicle id="57" type="car" depart="114.00">
        <route edges="C2B2 B2B1 B1C1 C1D1 D1D0"/>
    </vehicle>
    <vehicle id="58" type="car" depart="116.00">
        <route edges="B1A1 A1A2 A2B2 B2C2 C2D2 D2D3 D3C3"/>
    </vehicle>
    <vehicle id="59" type="car" depart="118.00">
        <route edges="A1B1 B1B2 B2C2 C2D2 D2D1 D1C1"/>
    </vehicle>
    <vehicle id="60" type="car" depart="120.00">
        <route edges="B1A1 A1A2 A2B2 B2B3 B3A3"/>
    </vehicle>
    <vehicle id="61" type="car" depart="122.00">
        <route edges="A2A3 A3B3 B3B2 B2B1 B1B0 B0C0 C0C1"/>
    </vehicle>
    <vehicle id="62" type="car" depart="124.00">
        <route edges="D1D0 D0C0 C0B0 B0B1 B1A1"/>
    </vehicle>
    <vehicle id="63" type="car" depart="126.00">
        <route edges="C2C1 C1C0 C0D0"/>
    </vehicle>
    <vehicle id="64" type="car" depart="128.00">
        <route edges="D2C2 C2B2 B2A2 A2A1 A1A0"/>
    </vehicle>
    <vehicle id="65" type="car" depart="130.00">
        <route edges="A3B3 B3C3 C3C2 C2C1 C1C0"/>
    </vehicle>
    <vehicle id="66" type="car" depart="132.00">
        <route edges="A0A1 A1A2 A2B2"/>
    </vehicle>
    <vehicle id="67" type="car" depart="134.00">
        <route edges="B1C1 C1C2 C2C3 C3D3"/>
    </vehicle>
    <vehicle id="68" type="car" depart="136.00">
        <route edges="A2B2 B2B3 B3C3 C3D3 D3D2"/>
    </vehicle>
    <vehicle id="69" type="car" depart="138.00">
        <route edges="B3B2 B2B1 B1A1 A1A0 A0B0 B0B1"/>
    </vehicle>
    <vehicle id="70" type="car" depart="140.00">
        <route edges="C0C1 C1B1 B1A1 A1A2"/>
    </vehicle>
    <vehicle id="71" type="car" depart="142.00">
        <route edges="D2C2 C2C3 C3B3 B3B2"/>
    </vehicle>
    <vehicle id="72" type="car" depart="144.00">
        <route edges="D1C1 C1C2 C2D2 D2D3 D3C3"/>
    </vehicle>
    <vehicle id="73" type="car" depart="146.00">
        <route edges="B1B0 B0C0 C0C1 C1C2 C2C3 C3B3"/>
    </vehicle>
    <vehicle id="74" type="car" depart="148.00">
        <route edges="D3C3 C3C2 C2C1 C1D1"/>
    </vehicle>
    <vehicle id="75" type="car" depart="150.00">
        <route edges="C3B3 B3A3 A3A2 A2A1 A1A0"/>
    </vehicle>
    <vehicle id="76" type="car" depart="152.00">
        <route edges="C0B0 B0B1 B1B2 B2B3 B3A3"/>
    </vehicle>
    <vehicle id="77" type="car" depart="154.00">
        <route edges="B3C3 C3C2 C2C1 C1C0"/>
    </vehicle>
    <vehicle id="78" type="car" depart="156.00">
        <route edges="B2A2 A2A3 A3B3 B3C3 C3D3 D3D2"/>
    </vehicle>
    <vehicle id="79" type="car" depart="158.00">
        <route edges="B0C0 C0C1 C1C2 C2C3 C3D3"/>
    </vehicle>
    <vehicle id="80" type="car" depart="160.00">
        <route edges="A1A2 A2B2 B2C2 C2D2 D2D1 D1D0"/>
    </vehicle>
    <vehicle id="81" type="car" depart="162.00">
        <route edges="B3A3 A3A2 A2B2 B2C2 C2C1"/>
    </vehicle>
    <vehicle id="82" type="car" depart="164.00">
        <route edges="A3B3 B3B2 B2B1 B1A1 A1A0"/>
    </vehicle>
    <vehicle id="83" type="car" depart="166.00">
        <route edges="D2D3 D3C3 C3B3 B3B2 B2B1 B1B0 B0A0"/>
    </vehicle>
    <vehicle id="84" type="car" depart="168.00">
        <route edges="B2B1 B1B0 B0C0 C0D0"/>
    </vehicle>
    <vehicle id="85" type="car" depart="170.00">
        <route edges="A2B2 B2B3 B3C3 C3D3 D3D2"/>
    </vehicle>
    <vehicle id="86" type="car" depart="172.00">
        <route edges="D3D2 D2D1 D1C1 C1B1 B1A1 A1A2 A2B2"/>
    </vehicle>
    <vehicle id="87" type="car" depart="174.00">
        <route edges="D1D2 D2C2 C2B2 B2B3 B3C3"/>
    </vehicle>
    <vehicle id="88" type="car" depart="176.00">
        <route edges="D2D1 D1C1 C1B1 B1B2"/>
    </vehicle>
    <vehicle id="89" type="car" depart="178.00">
        <route edges="C1C2 C2B2 B2B1 B1B0 B0A0"/>
    </vehicle>
    <vehicle id="90" type="car" depart="180.00">
        <route edges="B1C1 C1D1 D1D2 D2D3 D3C3"/>
    </vehicle>
    <vehicle id="91" type="car" depart="182.00">
        <route edges="A0B0 B0B1 B1A1 A1A2 A2B2"/>
    </vehicle>
    <vehicle id="92" type="car" depart="184.00">
        <route edges="B0C0 C0C1 C1C2 C2C3 C3D3"/>
    </vehicle>
    <vehicle id="93" type="car" depart="186.00">
        <route edges="D1C1 C1B1"/>
    </vehicle>
    <vehicle id="94" type="car" depart="188.00">
        <route edges="C2D2 D2D1 D1D0 D0C0"/>
    </vehicle>
    <vehicle id="95" type="car" depart="190.00">
        <route edges="D1D0 D0C0 C0B0 B0B1 B1A1 A1A0 A0B0"/>
    </vehicle>
    <vehicle id="96" type="car" depart="192.00">
        <route edges="A0A1 A1A2 A2B2 B2C2 C2D2 D2D1 D1C1"/>
    </vehicle>
    <vehicle id="97" type="car" depart="194.00">
        <route edges="D3C3 C3C2 C2C1 C1C0 C0B0"/>
    </vehicle>
    <vehicle id="98" type="car" depart="196.00">
        <route edges="D2C2 C2C1 C1C0 C0B0"/>
    </vehicle>
    <vehicle id="99" type="car" depart="198.00">
        <route edges="D0C0 C0B0 B0B1 B1B2 B2B3 B3C3 C3C2"/>
    </vehicle>
    <vehicle id="100" type="car" depart="200.00">
        <route edges="D3D2 D2C2 C2C3 C3B3"/>
    </vehicle>
    <vehicle id="101" type="car" depart="202.00">
        <route edges="D2C2 C2B2 B2A2 A2A3 A3B3"/>
    </vehicle>
    <vehicle id="102" type="car" depart="204.00">
        <route edges="D0D1 D1D2 D2C2 C2B2 B2B3 B3C3"/>
    </vehicle>
    <vehicle id="103" type="car" depart="206.00">
        <route edges="C3D3 D3D2 D2C2 C2B2 B2B1"/>
    </vehicle>
    <vehicle id="104" type="car" depart="208.00">
        <route edges="D0C0 C0C1 C1C2 C2B2"/>
    </vehicle>
    <vehicle id="105" type="car" depart="210.00">
        <route edges="A0A1 A1A2 A2B2 B2B3 B3A3 A3A2"/>
    </vehicle>
    <vehicle id="106" type="car" depart="212.00">
        <route edges="A1A2 A2B2 B2C2 C2D2 D2D1 D1D0"/>
    </vehicle>
    <vehicle id="107" type="car" depart="214.00">
        <route edges="D2D3 D3C3 C3B3 B3B2 B2B1 B1B0"/>
    </vehicle>
    <vehicle id="108" type="car" depart="216.00">
        <route edges="B2B3 B3C3 C3D3 D3D2 D2D1 D1D0 D0C0"/>
    </vehicle>
    <vehicle id="109" type="car" depart="218.00">
        <route edges="A1A0 A0B0 B0C0 C0C1 C1D1"/>
    </vehicle>
    <vehicle id="110" type="car" depart="220.00">
        <route edges="D0D1 D1C1 C1B1 B1A1 A1A0"/>
    </vehicle>
    <vehicle id="111" type="car" depart="222.00">
        <route edges="A0B0 B0B1 B1B2 B2C2"/>
    </vehicle>
    <vehicle id="112" type="car" depart="224.00">
        <route edges="B3C3 C3D3 D3D2 D2D1 D1D0"/>
    </vehicle>
    <vehicle id="113" type="car" depart="226.00">
        <route edges="A2B2 B2B3 B3C3 C3D3 D3D2"/>
    </vehicle>
    <vehicle id="114" type="car" depart="228.00">
        <route edges="B2B1 B1A1 A1A0"/>
    </vehicle>
    <vehicle id="115" type="car" depart="230.00">
        <route edges="A0B0 B0C0 C0C1 C1C2"/>
    </vehicle>
    <vehicle id="116" type="car" depart="232.00">
        <route edges="C1D1 D1D2 D2C2 C2B2 B2A2 A2A1"/>
    </vehicle>
    <vehicle id="117" type="car" depart="234.00">
        <route edges="B2B1 B1C1 C1C2 C2C3 C3D3"/>
    </vehicle>
    <vehicle id="118" type="car" depart="236.00">
        <route edges="B3C3 C3C2 C2C1 C1D1 D1D2"/>
    </vehicle>
    <vehicle id="119" type="car" depart="238.00">
        <route edges="A2A1 A1B1 B1B2 B2C2 C2C1"/>
    </vehicle>
    <vehicle id="120" type="car" depart="240.00">
        <route edges="C1C2 C2C3 C3D3"/>
    </vehicle>
    <vehicle id="121" type="car" depart="242.00">
        <route edges="A2A3 A3B3 B3C3 C3D3 D3D2 D2C2"/>
    </vehicle>
    <vehicle id="122" type="car" depart="244.00">
        <route edges="D0C0 C0B0"/>
    </vehicle>
    <vehicle id="123" type="car" depart="246.00">
        <route edges="C3D3 D3D2 D2C2 C2C3 C3B3 B3A3"/>
    </vehicle>
    <vehicle id="124" type="car" depart="248.00">
        <route edges="C3C2 C2B2 B2B3 B3A3"/>
    </vehicle>
    <vehicle id="125" type="car" depart="250.00">
        <route edges="C3D3 D3D2 D2D1 D1C1 C1B1 B1A1 A1A2"/>
    </vehicle>
    <vehicle id="126" type="car" depart="252.00">
        <route edges="A1A0 A0B0 B0C0 C0C1 C1C2 C2D2 D2D1"/>
    </vehicle>
    <vehicle id="127" type="car" depart="254.00">
        <route edges="D2D3 D3C3 C3C2 C2B2"/>
    </vehicle>
    <vehicle id="128" type="car" depart="256.00">
        <route edges="C1B1 B1B0 B0A0"/>
    </vehicle>
    <vehicle id="129" type="car" depart="258.00">
        <route edges="A1B1 B1B0 B0C0 C0D0 D0D1"/>
    </vehicle>
    <vehicle id="130" type="car" depart="260.00">
        <route edges="D1D2 D2C2 C2C3 C3D3"/>
    </vehicle>
    <vehicle id="131" type="car" depart="262.00">
        <route edges="A0B0 B0B1 B1B2 B2B3 B3A3"/>
    </vehicle>
    <vehicle id="132" type="car" depart="264.00">
        <route edges="C2C1 C1B1 B1A1 A1A0 A0B0"/>
    </vehicle>
    <vehicle id="133" type="car" depart="266.00">
        <route edges="C2D2 D2D1 D1C1 C1B1 B1A1 A1A2"/>
    </vehicle>
    <vehicle id="134" type="car" depart="268.00">
        <route edges="A0B0 B0B1 B1C1"/>
    </vehicle>
    <vehicle id="135" type="car" depart="270.00">
        <route edges="A0A1 A1B1 B1C1 C1D1 D1D2 D2D3 D3C3"/>
    </vehicle>
    <vehicle id="136" type="car" depart="272.00">
        <route edges="D0D1 D1C1 C1B1 B1A1 A1A2"/>
    </vehicle>
    <vehicle id="137" type="car" depart="274.00">
        <route edges="D1D2 D2C2 C2B2 B2A2 A2A3 A3B3"/>
    </vehicle>
    <vehicle id="138" type="car" depart="276.00">
        <route edges="A3B3 B3C3 C3C2 C2C1"/>
    </vehicle>
    <vehicle id="139" type="car" depart="278.00">
        <route edges="D2D3 D3C3 C3B3 B3A3 A3A2 A2A1"/>
    </vehicle>
    <vehicle id="140" type="car" depart="280.00">
        <route edges="A0A1 A1B1 B1B2 B2A2"/>
    </vehicle>
    <vehicle id="141" type="car" depart="282.00">
        <route edges="A0B0 B0C0 C0C1 C1C2"/>
    </vehicle>
    <vehicle id="142" type="car" depart="284.00">
        <route edges="D1D0 D0C0 C0B0 B0B1 B1B2 B2B3 B3A3 A3A2"/>
    </vehicle>
    <vehicle id="143" type="car" depart="286.00">
        <route edges="A2A1 A1B1 B1C1"/>
    </vehicle>
    <vehicle id="144" type="car" depart="288.00">
        <route edges="D3C3 C3B3 B3B2 B2A2 A2A3"/>
    </vehicle>
    <vehicle id="145" type="car" depart="290.00">
        <route edges="D3C3 C3B3 B3B2 B2A2"/>
    </vehicle>
    <vehicle id="146" type="car" depart="292.00">
        <route edges="B3B2 B2B1 B1B0"/>
    </vehicle>
    <vehicle id="147" type="car" depart="294.00">
        <route edges="C1D1 D1D2 D2D3 D3C3 C3B3 B3A3 A3A2"/>
    </vehicle>
    <vehicle id="148" type="car" depart="296.00">
        <route edges="D3D2 D2C2 C2B2 B2A2 A2A1 A1B1"/>
    </vehicle>
    <vehicle id="149" type="car" depart="298.00">
        <route edges="D0C0 C0B0 B0B1 B1B2"/>
    </vehicle>
</routes>
